import jax
import jax.numpy as jnp
import numpy as np

from qdjax import archive


def _items(values):
    values = jnp.asarray(values, jnp.float32)
    return {"x": values, "v": jnp.stack([values, -values], -1)}


def test_add_appends_masked_items_in_order():
    a = archive.empty_archive({"x": jnp.float32(0), "v": jnp.zeros(2)}, capacity=6)
    a = archive.add(a, _items([1, 2, 3, 4]), jnp.array([True, False, True, True]))
    assert int(a.count) == 3 and int(a.dropped) == 0
    np.testing.assert_array_equal(np.asarray(a.data["x"]), [1, 3, 4, 0, 0, 0])
    np.testing.assert_array_equal(np.asarray(a.mask), [1, 1, 1, 0, 0, 0])
    a = archive.add(a, _items([7, 8]), jnp.array([True, True]))
    np.testing.assert_array_equal(np.asarray(a.data["x"]), [1, 3, 4, 7, 8, 0])
    np.testing.assert_array_equal(np.asarray(a.data["v"])[:, 1], [-1, -3, -4, -7, -8, 0])


def test_overflow_drops_new_items_and_counts_them():
    a = archive.empty_archive({"x": jnp.float32(0), "v": jnp.zeros(2)}, capacity=3)
    a = archive.add(a, _items([1, 2]), jnp.array([True, True]))
    a = archive.add(a, _items([3, 4, 5]), jnp.array([True, True, True]))
    assert int(a.count) == 3 and int(a.dropped) == 2
    np.testing.assert_array_equal(np.asarray(a.data["x"]), [1, 2, 3])  # old entries untouched


def test_add_is_jittable_and_vmappable():
    a = archive.empty_archive({"x": jnp.float32(0), "v": jnp.zeros(2)}, capacity=4)
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), a)
    items = jax.vmap(_items)(jnp.array([[1.0, 2.0], [3.0, 4.0]]))
    masks = jnp.array([[True, False], [True, True]])
    out = jax.jit(jax.vmap(archive.add))(batch, items, masks)
    np.testing.assert_array_equal(np.asarray(out.count), [1, 2])
    np.testing.assert_array_equal(np.asarray(out.data["x"]), [[1, 0, 0, 0], [3, 4, 0, 0]])
