"""The autoencoders as the authors' PyTorch code builds and initialises them (AUDIT #9, #10).

References are written here by hand, not read from qdjax: the ICRA TAXONS ConvAE's layer list
(GPaolo/taxons core/metrics/ae.py: every layer bias=False; encoder Conv -> SELU -> BatchNorm;
decoder BatchNorm after the reshape and before each transposed conv), and PyTorch's default
initialisation: kaiming_uniform_(a=sqrt(5)) weights, i.e. U(-b, b) with
b = sqrt(3) * sqrt(2 / (1 + a^2)) / sqrt(fan_in) = 1 / sqrt(fan_in), biases U(-1/sqrt(fan_in), ...),
where fan_in = weight.size(1) x kernel area: in_channels x 16 for Conv2d, *out_channels* x 16 for
ConvTranspose2d (its weight is (in, out, kh, kw)), in_features for Linear.
"""
from __future__ import annotations

import functools
import itertools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qdjax import autoencoder as ae_lib

# (layer, input channels/features, output channels/features), in call order.
ICRA_TAXONS_LAYERS = [
    ("conv", 3, 32), ("bn", 32, 32), ("conv", 32, 128), ("bn", 128, 128), ("conv", 128, 128), ("bn", 128, 128),
    ("conv", 128, 64), ("bn", 64, 64),
    ("linear", 64 * 4 * 4, 1024), ("linear", 1024, 256), ("linear", 256, 10),
    ("linear", 10, 256), ("linear", 256, 32 * 4 * 4),
    ("bn", 32, 32), ("deconv", 32, 64), ("bn", 64, 64), ("deconv", 64, 32), ("bn", 32, 32), ("deconv", 32, 32),
    ("bn", 32, 32), ("deconv", 32, 3),
]
STAX_LAYERS = [
    ("conv", 3, 32), ("conv", 32, 64), ("conv", 64, 32), ("conv", 32, 16), ("linear", 16 * 4 * 4, 10),
    ("linear", 10, 256), ("deconv", 16, 32), ("deconv", 32, 64), ("deconv", 64, 32), ("deconv", 32, 3),
]
TYPES = {ae_lib.Conv: "conv", ae_lib.Deconv: "deconv", ae_lib.Linear: "linear", nn.BatchNorm: "bn"}


def calls(kind: str, x, shapes_only: bool = False):
    """Every leaf layer's call in evaluation mode, in order: (type, module, input, output), from
    one jitted forward pass (op by op, every layer would compile on its own: ~20 s per
    autoencoder on 2 cores). `shapes_only`: traced, not run (ShapeDtypeStructs), the initialisation
    too (run op by op, it alone takes ~15 s per autoencoder)."""
    init = lambda key: ae_lib.init_ae(kind, key)
    s = jax.eval_shape(init, jax.random.key(0)) if shapes_only else init(jax.random.key(0))
    layers = []

    def record(next_fun, args, kwargs, context):
        y = next_fun(*args, **kwargs)
        if context.method_name == "__call__" and type(context.module) in TYPES:
            layers.append((TYPES[type(context.module)], context.module, args[0], y))
        return y

    def apply(s, x):
        layers.clear()
        with nn.intercept_methods(record):
            z, rec = ae_lib.make_module(kind).apply({"params": s.params, "batch_stats": s.batch_stats}, x, False)
        return z, rec, [(a, y) for _, _, a, y in layers]

    z, rec, values = jax.eval_shape(apply, s, x) if shapes_only else jax.jit(apply)(s, x)
    return s, [(t, m, a, y) for (t, m, _, _), (a, y) in zip(layers, values)], z, rec


@pytest.fixture(scope="module")
def frames():
    return jax.random.uniform(jax.random.key(1), (4, 64, 64, 3))


def test_icra_taxons_layers_parameters_and_order(frames):
    s, seq, z, rec = calls("taxons", frames)
    assert [(t, a.shape[-1], y.shape[-1]) for t, _, a, y in seq] == ICRA_TAXONS_LAYERS
    # No layer has a bias; BatchNorm keeps PyTorch's affine scale and shift.
    params = s.params
    for name, p in params.items():
        if "norm" in name:
            assert sorted(p) == ["bias", "scale"]
        else:
            assert sorted(p) == ["kernel"], name
    expected = sum((16 if t in ("conv", "deconv") else 1) * i * o if t != "bn" else 2 * o
                   for t, i, o in ICRA_TAXONS_LAYERS)
    assert expected == (16 * (3 * 32 + 32 * 128 + 128 * 128 + 128 * 64) + 2 * (32 + 128 + 128 + 64)
                        + 1024 * 1024 + 1024 * 256 + 256 * 10 + 10 * 256 + 256 * 512
                        + 2 * (32 + 64 + 32 + 32) + 16 * (32 * 64 + 64 * 32 + 32 * 32 + 32 * 3)) == 1_991_680
    assert ae_lib.count_params(params) == expected
    assert len(jax.tree.leaves(s.batch_stats)) == 2 * 8  # 4 + 4 BatchNorms, mean and var each
    # Activations between the layers, as the code's nn.Sequential: encoder Conv -> SELU -> BN,
    # SELU after each Linear (the code too), decoder reshape -> BN -> ConvT -> SELU -> BN ...
    # -> ConvT -> ReLU.
    for (t0, _, _, y0), (t1, _, x1, _) in itertools.pairwise(seq):
        if t0 in ("conv", "linear", "deconv") and t1 != "linear" or t0 == "linear" and t1 == "linear":
            want = nn.selu(y0)
            if t1 == "linear":
                want = want.reshape(want.shape[0], -1)
            elif t0 == "linear":
                want = want.reshape(want.shape[0], 4, 4, 32)
            np.testing.assert_allclose(x1, want, atol=1e-6)
        elif t0 == "bn":
            np.testing.assert_array_equal(x1.reshape(x1.shape[0], -1), y0.reshape(y0.shape[0], -1))
    assert seq[7][0] == "bn" and seq[8][0] == "linear"  # the flattened input is the last BN's output
    np.testing.assert_allclose(z, nn.selu(seq[10][3]), atol=1e-6)
    np.testing.assert_allclose(rec, nn.relu(seq[-1][3]), atol=1e-6)
    np.testing.assert_array_equal(seq[0][2], frames)


def test_taxons_text_and_stax_keep_their_layers(frames):
    _, seq, _, _ = calls("stax", frames, shapes_only=True)
    assert [(t, a.shape[-1], y.shape[-1]) for t, _, a, y in seq] == STAX_LAYERS
    _, seq, _, _ = calls("taxons_text", frames, shapes_only=True)
    kinds = [t for t, *_ in seq]
    assert kinds == ["conv", "bn"] * 4 + ["linear"] * 5 + ["deconv", "bn"] * 3 + ["deconv"]
    params = jax.eval_shape(lambda key: ae_lib.init_ae("stax", key), jax.random.key(0)).params
    assert all("bias" in p for n, p in params.items())


def test_forward_and_training_step_under_jit(frames):
    s = jax.jit(lambda key: ae_lib.init_ae("taxons", key))(jax.random.key(0))
    codes, errors = jax.jit(lambda s, x: ae_lib.encode("taxons", s, x))(s, frames)
    assert codes.shape == (4, 10) and errors.shape == (4,) and bool(jnp.all(jnp.isfinite(errors)))
    step = jax.jit(lambda s, x, m: ae_lib.train_step("taxons", s, x, m))
    new, loss = step(s, frames, jnp.ones((4,), bool))
    assert np.isfinite(float(loss))
    moved = [float(jnp.abs(a - b).max()) for a, b in zip(jax.tree.leaves(new.batch_stats), jax.tree.leaves(s.batch_stats))]
    assert min(moved) > 0  # every BatchNorm's running statistics were updated in training mode


def torch_fan_in(layer: str, cin: int, cout: int) -> int:
    """PyTorch's _calculate_fan_in_and_fan_out: weight.size(1) x receptive field."""
    return {"conv": cin * 16, "deconv": cout * 16, "linear": cin}[layer]


def kaiming_uniform_bound(fan_in: int, a: float = math.sqrt(5)) -> float:
    gain = math.sqrt(2.0 / (1 + a * a))
    return math.sqrt(3.0) * gain / math.sqrt(fan_in)


@functools.cache
def leaf_layers(kind: str, init: str, seed: int = 0):
    """(layer type, cin, cout, kernel, bias or None) of every weighted layer, in call order. The
    initialisation is jitted, as inside a search's jitted init (op by op it takes ~15 s)."""
    s = jax.jit(lambda key: ae_lib.init_ae(kind, key, init))(jax.random.key(seed))
    _, seq, _, _ = calls(kind, jnp.zeros((2, 64, 64, 3)), shapes_only=True)
    flat = {tuple(str(k.key) for k in path): v for path, v in jax.tree_util.tree_leaves_with_path(s.params)}
    out = []
    for t, module, x, y in seq:
        if t == "bn":
            continue
        path = tuple(module.path)
        out.append((t, x.shape[-1], y.shape[-1], np.asarray(flat[path + ("kernel",)]),
                    None if path + ("bias",) not in flat else np.asarray(flat[path + ("bias",)])))
    return out


@pytest.mark.parametrize("kind", ["taxons", "stax"])
def test_torch_initialisation_per_layer(kind):
    layers = leaf_layers(kind, "torch")
    assert len(layers) == (4 + 5 + 4 if kind == "taxons" else 4 + 2 + 4)
    pooled = []
    for t, cin, cout, w, b in layers:
        bound = kaiming_uniform_bound(torch_fan_in(t, cin, cout))
        assert bound == pytest.approx(1 / math.sqrt(torch_fan_in(t, cin, cout)))
        n = w.size
        assert np.abs(w).max() <= bound * (1 + 1e-6), (t, cin, cout)
        # U(-b, b): variance b^2/3; the sample variance's relative standard error is
        # sqrt(4/5 - 4/9)... = 0.894 / sqrt(n).
        rel = w.var() / (bound ** 2 / 3) - 1
        assert abs(rel) < 6 * 0.894 / math.sqrt(n) + 1e-3, (t, cin, cout, rel)
        assert np.abs(w).max() > bound * (1 - 20 / n)  # reaches the bound: uniform, not normal
        assert abs(w.mean()) < 6 * bound / math.sqrt(3 * n)
        if b is not None:
            assert np.abs(b).max() <= bound * (1 + 1e-6)
            pooled.append(b / bound)
    if kind == "stax":  # biases U(-1/sqrt(fan_in), 1/sqrt(fan_in)): pooled b / bound ~ U(-1, 1)
        p = np.concatenate(pooled)
        assert p.size == 32 + 64 + 32 + 16 + 10 + 256 + 32 + 64 + 32 + 3
        assert abs(p.var() * 3 - 1) < 6 * 0.894 / math.sqrt(p.size)
    else:
        assert not pooled


def test_transposed_conv_fan_in_is_pytorchs():
    """STAX's ConvTranspose2d(32, 3): fan_in 3 x 16 = 48 (bound 0.144), not 32 x 16 = 512 (0.044)."""
    t, cin, cout, w, b = leaf_layers("stax", "torch")[-1]
    assert (t, cin, cout) == ("deconv", 32, 3)
    assert np.abs(w).max() > 0.12 and np.abs(b).max() <= 1 / math.sqrt(48)


def test_flax_initialisation_is_the_earlier_one():
    """init=flax: lecun_normal weights (variance 1 / (16 cin), flax's fan_in for both conv kinds),
    zero biases."""
    for t, cin, cout, w, b in leaf_layers("stax", "flax"):
        fan_in = cin * 16 if t in ("conv", "deconv") else cin
        rel = w.var() * fan_in - 1
        assert abs(rel) < 6 * math.sqrt(2 / w.size) + 0.02, (t, cin, cout, rel)
        assert np.all(b == 0)


def test_init_setting_reaches_the_search():
    import envs
    import qdjax

    env = envs.make_env("point2d")
    for init, nonzero in (("torch", True), ("flax", False)):
        algo = qdjax.make("stax", env, 1000, descriptor={"ae_init": init})
        # compiled: op by op, flax's initialisers compile dozens of small programs
        learner = jax.jit(lambda k, algo=algo: algo.descriptor.init(k, algo.task, algo))(jax.random.key(0))
        bias = learner.ae.params["enc_fc"]["bias"]
        assert bool(jnp.any(bias != 0)) == nonzero
    with pytest.raises(ValueError, match="descriptor.ae_init"):
        qdjax.make("stax", env, 1000, descriptor={"ae_init": "xavier"})
