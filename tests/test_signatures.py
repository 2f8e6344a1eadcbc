"""qdjax.signatures: truncated signatures and log-signatures.

Against iisignature (skipped cleanly where it is not installed) and, always, against a slow
float64 numpy reference built from the definition (product of segment exponentials), hand-computed
paths (Lévy area, straight lines, BCH), and the algebraic identities (Chen, reversal,
reparametrisation, online = batch, zero increments exact).
"""
from __future__ import annotations

import itertools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qdjax import signatures as sg

DEPTHS = (1, 2, 3, 4, 5)
DIMS = (1, 2, 3, 4)
LENGTHS = (2, 10, 100)


# ------------------------------------------------------------------------------------------
# an independent float64 numpy reference: tensors as lists of levels of shape (d,) * k


def _np_mul(a, b, depth):
    """(1 + a) (x) (1 + b) - 1, levels 1..depth."""
    return [
        a[k - 1] + b[k - 1] + sum(np.multiply.outer(a[i - 1], b[k - i - 1]) for i in range(1, k))
        for k in range(1, depth + 1)
    ]


def _np_exp_segment(delta, depth):
    out, t = [], np.ones(())
    for k in range(1, depth + 1):
        t = np.multiply.outer(t, delta) / k
        out.append(t)
    return out


def _np_flat(levels):
    return np.concatenate([lv.ravel() for lv in levels])


def np_signature(path, depth):
    path = np.asarray(path, np.float64)
    d = path.shape[-1]
    s = [np.zeros((d,) * k) for k in range(1, depth + 1)]
    for delta in np.diff(path, axis=0):
        s = _np_mul(s, _np_exp_segment(delta, depth), depth)
    return _np_flat(s)


def _np_levels(flat, d, depth):
    out, o = [], 0
    for k in range(1, depth + 1):
        out.append(np.asarray(flat[o : o + d**k], np.float64).reshape((d,) * k))
        o += d**k
    return out


def np_tensor_exp(flat, d, depth):
    """exp(x) - 1 for x with zero scalar part."""
    x = _np_levels(flat, d, depth)
    total = [np.zeros_like(lv) for lv in x]
    power = [lv.copy() for lv in x]  # x^n / n!
    for n in range(1, depth + 1):
        total = [t + p for t, p in zip(total, power)]
        nxt = []  # power (x) x / (n + 1), both with zero scalar part
        for k in range(1, depth + 1):
            acc = np.zeros_like(x[k - 1])
            for i in range(1, k):
                acc = acc + np.multiply.outer(power[i - 1], x[k - i - 1])
            nxt.append(acc / (n + 1))
        power = nxt
    return _np_flat(total)


def random_path(rng, T, d, scale=1.0):
    steps = rng.standard_normal((T - 1, d)) * scale / math.sqrt(max(T - 1, 1))
    return np.concatenate([rng.standard_normal((1, d)), steps]).cumsum(axis=0)


def padded_batch(rng, d):
    """Paths of lengths 2, 10, 100 padded to 100 points by repeating their last point (zero
    increments), so that one compilation serves all three lengths."""
    paths = [random_path(rng, T, d) for T in LENGTHS]
    batch = np.stack([np.concatenate([p, np.repeat(p[-1:], 100 - len(p), axis=0)]) for p in paths])
    return paths, batch.astype(np.float32)


def close(mine, ref, tol=2e-5):
    """Equal to float32 tolerance, relative to the reference's scale."""
    mine, ref = np.asarray(mine, np.float64), np.asarray(ref, np.float64)
    assert mine.shape == ref.shape
    scale = max(1.0, float(np.abs(ref).max(initial=0.0)))
    err = float(np.abs(mine - ref).max(initial=0.0))
    assert err <= tol * scale, f"max abs error {err:.3g} at scale {scale:.3g}"
    return err, err / scale


# ------------------------------------------------------------------------------------------
# sizes, words, layout


def test_sizes_of_the_thesis_descriptors():
    assert [sg.signature_size(d, k) for d, k in [(2, 5), (3, 5), (2, 2), (3, 2)]] == [62, 363, 6, 12]
    assert [sg.log_signature_size(d, k) for d, k in [(2, 5), (3, 5), (2, 2), (3, 2)]] == [14, 80, 3, 6]
    assert sg.signature_size(1, 5) == 5 and sg.log_signature_size(1, 5) == 1
    for d in DIMS:
        for k in DEPTHS:
            assert sg.signature_size(d, k) == sum(d**j for j in range(1, k + 1))
            if d > 1:
                assert sg.signature_size(d, k) == (d ** (k + 1) - d) // (d - 1)
            assert sg.log_signature_size(d, k) == len(sg.lyndon_words(d, k))
    with pytest.raises(ValueError):
        sg.signature_size(0, 3)
    with pytest.raises(ValueError):
        sg.signature_size(2, 0)


def test_lyndon_words_are_lyndon_and_ordered():
    assert sg.lyndon_words(2, 3) == ((0,), (1,), (0, 1), (0, 0, 1), (0, 1, 1))
    assert sg.lyndon_words(1, 4) == ((0,),)
    for d in (2, 3, 4):
        words = sg.lyndon_words(d, 5)
        assert len(set(words)) == len(words)
        assert list(words) == sorted(words, key=lambda w: (len(w), w))
        for w in words:
            assert all(w < w[i:] for i in range(1, len(w))), w  # smaller than its proper suffixes
        # every Lyndon word is there: count the aperiodic necklaces of each length by brute force
        for k in range(1, 5):
            brute = [w for w in itertools.product(range(d), repeat=k) if all(w < w[i:] + w[:i] for i in range(1, k))]
            assert brute == [w for w in words if len(w) == k]


def test_word_layout_is_lexicographic_level_by_level():
    d = 3
    words = [w for k in range(1, 4) for w in itertools.product(range(d), repeat=k)]
    assert [sg.word_index(w, d) for w in words] == list(range(sg.signature_size(d, 3)))
    assert sg.word_index((0, 1), 2) == 3 and sg.word_index((1, 0), 2) == 4
    with pytest.raises(ValueError):
        sg.word_index((2,), 2)


def test_update_cost_documented():
    assert sg._update_flops(2, 5) == 226
    assert sg._update_flops(3, 5) == 1071


# ------------------------------------------------------------------------------------------
# hand-computed paths and identities (no reference library needed)


def test_level_one_is_the_total_increment():
    rng = np.random.default_rng(1)
    for d in DIMS:
        p = random_path(rng, 17, d).astype(np.float32)
        s = np.asarray(sg.signature(p, 3))
        close(s[:d], p[-1] - p[0], tol=1e-6)


def test_levy_area_of_the_unit_square():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]], np.float32)
    for path, area in [(square, 1.0), (square[::-1], -1.0), (square + 5.0, 1.0)]:
        s = np.asarray(sg.signature(path, 2))
        s12, s21 = s[sg.word_index((0, 1), 2)], s[sg.word_index((1, 0), 2)]
        assert (s12 - s21) / 2 == pytest.approx(area, abs=1e-6)
        assert s12 + s21 == pytest.approx(0.0, abs=1e-6)  # closed loop: symmetric part Δ1Δ2 = 0
        np.testing.assert_allclose(s[:2], 0.0, atol=1e-6)
        # the log-signature's level-2 coefficient on [1,2] is the Lévy area
        assert float(sg.log_signature(path, 2)[2]) == pytest.approx(area, abs=1e-6)
    # a triangle (0,0) -> (2,0) -> (0,1): chord closes it, area 1
    tri = np.array([[0, 0], [2, 0], [0, 1]], np.float32)
    s = np.asarray(sg.signature(tri, 2))
    assert (s[sg.word_index((0, 1), 2)] - s[sg.word_index((1, 0), 2)]) / 2 == pytest.approx(1.0, abs=1e-6)


def test_straight_line_is_the_exponential_of_its_increment():
    rng = np.random.default_rng(2)
    for d in DIMS:
        delta = rng.standard_normal(d)
        expected = _np_flat(_np_exp_segment(delta, 5))  # delta^{(x)k} / k!
        start = rng.standard_normal(d)
        line = start + np.linspace(0, 1, 7)[:, None] * delta  # seven collinear points
        close(sg.signature(line.astype(np.float32), 5), expected)
        close(sg.signature(np.stack([start, start + delta]).astype(np.float32), 5), expected)


@pytest.mark.parametrize("depth", DEPTHS)
@pytest.mark.parametrize("d", DIMS)
def test_against_numpy_definition(d, depth):
    rng = np.random.default_rng(10 * d + depth)
    paths, batch = padded_batch(rng, d)
    got = np.asarray(sg.signature(batch, depth))
    for p, s in zip(paths, got):
        close(s, np_signature(p, depth))


def test_chen_identity_on_concatenations():
    rng = np.random.default_rng(3)
    for d, depth in [(2, 5), (4, 3)]:
        a, b, c = (random_path(rng, 10, d).astype(np.float32) for _ in range(3))
        b = b - b[0] + a[-1]  # starts where a ends
        whole = np.concatenate([a, b[1:]])
        sa, sb, sc = (sg.signature(x, depth) for x in (a, b, c))
        close(sg.signature_combine(sa, sb, depth), sg.signature(whole, depth))
        # translation invariance: b's signature does not depend on where it starts
        close(sg.signature(b + 3.0, depth), sb)
        close(
            sg.signature_combine(sg.signature_combine(sa, sb, depth), sc, depth),
            sg.signature_combine(sa, sg.signature_combine(sb, sc, depth), depth),
        )


def test_path_then_its_reverse_is_trivial():
    rng = np.random.default_rng(4)
    for d, depth in [(3, 5), (4, 3)]:
        p = random_path(rng, 30, d).astype(np.float32)
        there, back = sg.signature(p, depth), sg.signature(p[::-1], depth)
        close(sg.signature_combine(there, back, depth), np.zeros(sg.signature_size(d, depth)), tol=1e-5)
        close(sg.signature(np.concatenate([p, p[::-1][1:]]), depth), np.zeros(sg.signature_size(d, depth)), tol=1e-5)


def test_invariant_under_reparametrisation():
    rng = np.random.default_rng(5)
    p = random_path(rng, 8, 3)
    fine = [p[0]]
    for x, y in zip(p[:-1], p[1:]):  # extra points on each straight segment, some repeated
        for t in sorted(rng.uniform(0, 1, 3)) + [0.5, 0.5, 1.0]:
            fine.append(x + t * (y - x))
    fine = np.array(fine)
    close(sg.signature(fine.astype(np.float32), 5), sg.signature(p.astype(np.float32), 5))
    close(sg.log_signature(fine.astype(np.float32), 4), sg.log_signature(p.astype(np.float32), 4))


def accumulate(path, depth):
    """The online accumulator over a whole path, in one jitted scan."""
    d = path.shape[-1]
    step = lambda s, dx: (sg.signature_update(s, dx, depth), None)  # noqa: E731
    return jax.lax.scan(step, sg.signature_init(d, depth), jnp.diff(path, axis=0))[0]


def test_online_accumulator_equals_batch():
    rng = np.random.default_rng(6)
    for d, depth in [(2, 5), (3, 5), (1, 3)]:
        p = jnp.asarray(random_path(rng, 50, d), jnp.float32)
        state = jax.jit(accumulate, static_argnums=1)(p, depth)
        assert [lv.shape for lv in state] == [(d,) * k for k in range(1, depth + 1)]
        close(sg.signature_flatten(state), sg.signature(p, depth), tol=1e-6)
        s = sg.signature_init(d, depth)  # step by step outside any scan
        for dx in np.diff(np.asarray(p), axis=0):
            s = sg.signature_update(s, dx, depth)
        close(sg.signature_flatten(s), sg.signature(p, depth), tol=1e-6)
        close(sg.signature_to_log(s, depth), sg.log_signature(p, depth), tol=1e-5)  # from the state itself


def test_zero_increments_leave_the_state_unchanged_exactly():
    rng = np.random.default_rng(7)
    for d, depth in [(2, 5), (3, 5)]:
        s = accumulate(jnp.asarray(random_path(rng, 30, d), jnp.float32), depth)
        for zero in (np.zeros(d, np.float32), -np.zeros(d, np.float32)):
            for new, old in zip(sg.signature_update(s, zero, depth), s):
                assert np.array_equal(np.asarray(new), np.asarray(old))
        # an episode that ends early pads with zero increments: same signature, bit for bit
        p = random_path(rng, 30, d).astype(np.float32)
        padded = np.concatenate([p, np.repeat(p[-1:], 70, axis=0)])
        a = np.asarray(sg.signature(np.stack([padded, padded]), depth))[0]
        b = np.asarray(sg.signature(np.stack([p, p]), depth))[0]
        assert np.array_equal(a, b)
    assert np.array_equal(np.asarray(sg.signature_flatten(sg.signature_init(2, 5))), np.zeros(62, np.float32))
    assert sg.signature_flatten(sg.signature_init(3, 2, batch_shape=(4,))).shape == (4, 12)


def test_update_broadcasts_and_checks_sizes():
    rng = np.random.default_rng(8)
    s = sg.signature_init(2, 3, batch_shape=(5,))
    dx = jnp.asarray(rng.standard_normal((5, 2)), jnp.float32)
    out = sg.signature_flatten(sg.signature_update(s, dx, 3))
    close(out, np.stack([np_signature(np.stack([np.zeros(2), x]), 3) for x in np.asarray(dx)]))
    broadcast = sg.signature_update(sg.signature_init(2, 3), dx, 3)  # one state, five increments
    assert [lv.shape for lv in broadcast] == [(5, 2), (5, 2, 2), (5, 2, 2, 2)]
    with pytest.raises(ValueError):
        sg.signature_update(sg.signature_init(3, 3), dx, 3)  # d = 3 state, d = 2 increments
    with pytest.raises(ValueError):
        sg.signature_update(sg.signature_init(2, 3), dx, 4)  # depth 3 state, depth 4 asked
    with pytest.raises(ValueError):
        sg.signature_update(sg.signature(np.zeros((2, 2)), 3), dx, 3)  # a flat signature is no state


def test_log_signature_of_a_straight_line():
    rng = np.random.default_rng(9)
    for d, depth in [(2, 5), (3, 5), (4, 3), (1, 4)]:
        delta = rng.standard_normal(d)
        line = np.stack([np.zeros(d), delta / 3, delta]).astype(np.float32)
        expected = np.zeros(sg.log_signature_size(d, depth))
        expected[:d] = delta
        close(sg.log_signature(line, depth), expected, tol=1e-5)


def test_log_signature_of_two_segments_is_bch():
    # x then y: log(e^{a e1} e^{b e2}) = a e1 + b e2 + ab/2 [1,2] + a²b/12 [1,[1,2]]
    #           + ab²/12 [[1,2],2] + a²b²/24 [1,[[1,2],2]] + (degree 5 and up)
    a, b = 0.7, -1.3
    path = np.array([[0, 0], [a, 0], [a, b]], np.float32)
    expected = [a, b, a * b / 2, a * a * b / 12, a * b * b / 12, 0.0, a * a * b * b / 24, 0.0]
    close(sg.log_signature(path, 4), expected, tol=1e-6)


def test_log_signature_is_the_lie_element_of_the_tensor_log():
    # sum_w c_w P_w, P_w expanded on words, is log(S) itself: checks the Lyndon solve (which
    # is not the identity for d >= 3 from level 3 on) and that log(S) is a Lie element
    rng = np.random.default_rng(11)
    for d, depth in [(3, 5), (4, 4), (2, 5)]:
        p = random_path(rng, 25, d).astype(np.float32)
        tl = np.asarray(sg.tensor_log(sg.signature(p, depth), depth), np.float64)
        coeffs = np.asarray(sg.log_signature(p, depth), np.float64)
        rebuilt = np.zeros_like(tl)
        for c, w in zip(coeffs, sg.lyndon_words(d, depth)):
            for word, m in sg._bracket_expansion(w).items():
                rebuilt[sg.word_index(word, d)] += c * m
        close(rebuilt, tl, tol=2e-5)
    # where the solve is not the identity: d = 2 from level 5, d >= 3 from level 3
    solved = {(d, k) for d in (2, 3, 4) for k in DEPTHS if sg._lyndon_projection(d, k)[1] is not None}
    assert solved == {(2, 5)} | {(d, k) for d in (3, 4) for k in (3, 4, 5)}


def test_tensor_log_inverts_the_exponential():
    rng = np.random.default_rng(12)
    for d, depth in [(2, 5), (3, 4)]:
        s = np.asarray(sg.signature(random_path(rng, 40, d).astype(np.float32), depth))
        close(np_tensor_exp(np.asarray(sg.tensor_log(s, depth)), d, depth), s, tol=2e-5)


def test_jit_vmap_grad():
    rng = np.random.default_rng(13)
    batch = jnp.asarray(rng.standard_normal((4, 6, 3)), jnp.float32)
    vm = jax.vmap(lambda p: sg.signature(p, 4))(batch)
    close(vm, sg.signature(batch, 4), tol=1e-6)
    close(jax.jit(sg.signature, static_argnames="depth")(batch, depth=4), sg.signature(batch, 4), tol=1e-6)
    close(jax.vmap(lambda p: sg.log_signature(p, 3))(batch), sg.log_signature(batch, 3), tol=1e-6)
    # grad of the Lévy area against the shoelace formula's gradient
    poly = jnp.asarray(rng.standard_normal((7, 2)), jnp.float32)

    def area(p):
        s = sg.signature(p, 2)
        return (s[sg.word_index((0, 1), 2)] - s[sg.word_index((1, 0), 2)]) / 2

    x, y = np.asarray(poly[:, 0], np.float64), np.asarray(poly[:, 1], np.float64)
    # closed by the chord: area = 1/2 sum_i (x_i y_{i+1} - x_{i+1} y_i) cyclically
    expected = np.stack([(np.roll(y, -1) - np.roll(y, 1)) / 2, (np.roll(x, 1) - np.roll(x, -1)) / 2], axis=1)
    close(jax.grad(area)(poly), expected, tol=1e-5)

    # grad through the online accumulator equals grad through the batch function
    weights = jnp.asarray(rng.standard_normal(14), jnp.float32)
    g1 = jax.grad(lambda p: jnp.dot(weights, sg.signature_flatten(accumulate(p, 3))))(poly)
    g2 = jax.grad(lambda p: jnp.dot(weights, sg.signature(p, 3)))(poly)
    close(g1, g2, tol=1e-5)
    g3 = jax.grad(lambda p: jnp.sum(sg.log_signature(p, 4) ** 2))(poly)
    assert np.all(np.isfinite(np.asarray(g3)))


# ------------------------------------------------------------------------------------------
# against iisignature


@pytest.fixture(scope="module")
def iis():
    # ImportError too: a compiled extension built against another numpy fails to load
    return pytest.importorskip("iisignature", exc_type=ImportError)


def _report(request, key, value):
    request.node.user_properties.append((key, value))


@pytest.mark.parametrize("depth", DEPTHS)
@pytest.mark.parametrize("d", DIMS)
def test_against_iisignature(iis, request, d, depth):
    rng = np.random.default_rng(100 * d + depth)
    paths, batch = padded_batch(rng, d)
    sig = sg.signature(batch, depth)
    logsig = np.asarray(sg.signature_to_log(sig, depth))
    expanded = np.asarray(sg.tensor_log(sig, depth))
    worst = [0.0, 0.0]
    for p, s, ls, x in zip(paths, np.asarray(sig), logsig, expanded):
        worst = np.maximum(worst, close(s, iis.sig(p, depth)))
        if d > 1:  # iisignature prepares log-signatures for d >= 2 only
            prep = iis.prepare(d, depth)
            assert iis.info(prep)["basis"] == "Lyndon"
            worst = np.maximum(worst, close(ls, iis.logsig(p, prep)))
            worst = np.maximum(worst, close(x, iis.logsig(p, iis.prepare(d, depth, "X"), "X")))
        else:
            close(ls, p[-1] - p[0])
    _report(request, "max_abs_err", float(worst[0]))
    _report(request, "max_rel_err", float(worst[1]))


def test_lyndon_basis_matches_iisignature(iis):
    for d in (2, 3, 4):
        for depth in DEPTHS:
            assert iis.basis(iis.prepare(d, depth)) == tuple(sg._bracket_string(w) for w in sg.lyndon_words(d, depth))
            assert iis.logsiglength(d, depth) == sg.log_signature_size(d, depth)
            assert iis.siglength(d, depth) == sg.signature_size(d, depth)


def test_time_sign_episode_against_iisignature(iis, request):
    # the thesis' TIME-SIGN: (x, y)/600 over a 2000-step episode plus linspace(0, 2001/2000) time
    rng = np.random.default_rng(14)
    xy = np.clip(0.1 + np.cumsum(rng.standard_normal((2001, 2)) * 0.004, axis=0), 0, 1)
    path = np.concatenate([xy, np.linspace(0, 2001 / 2000, 2001)[:, None]], axis=1)
    p32 = jnp.asarray(path, jnp.float32)
    online = sg.signature_flatten(jax.jit(accumulate, static_argnums=1)(p32, 5))
    assert online.shape == (363,)
    err = close(online, iis.sig(path, 5))
    close(sg.signature(p32[:, :2], 5), iis.sig(xy, 5))  # SIGN: 62 numbers
    close(sg.signature_to_log(online, 5), iis.logsig(path, iis.prepare(3, 5)))
    _report(request, "max_abs_err", err[0])


# ------------------------------------------------------------------------------------------
# timing: reported, not asserted


@pytest.mark.parametrize("d", (2, 3))
def test_timing_online_update_in_vmapped_scan(request, d, n_genomes=200, steps=2000, depth=5):
    ramp = jnp.arange(1, d + 1, dtype=jnp.float32)

    def move(phase, x, t):  # a cheap stand-in for an environment step
        return x + 0.01 * jnp.sin(phase + 0.003 * t * ramp)

    def vmapped(with_signature):  # vmap over genomes of a scan over time, as envs.base.evaluate
        def one(phase):
            def step(carry, t):
                x, s = carry
                x_new = move(phase, x, t)
                if with_signature:
                    s = sg.signature_update(s, x_new - x, depth)
                return (x_new, s), None

            s0 = sg.signature_init(d, depth) if with_signature else jnp.zeros(())
            return jax.lax.scan(step, (jnp.zeros(d), s0), jnp.arange(steps, dtype=jnp.float32))[0]

        return jax.jit(jax.vmap(one))

    phases = jnp.linspace(0.0, 1.0, n_genomes)[:, None] * jnp.ones(d)
    fns = {"increments only": vmapped(False), "with signature": vmapped(True)}
    for f in fns.values():
        jax.block_until_ready(f(phases))
    runs = {name: [] for name in fns}
    for _ in range(3):
        for name, f in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(phases))
            runs[name].append(time.perf_counter() - t0)
    base = min(runs["increments only"])
    flops = sg._update_flops(d, depth) * n_genomes * steps
    parts = [f"{name} {min(r) * 1e3:.1f} ms" for name, r in runs.items()]
    rate = flops / max(min(runs["with signature"]) - base, 1e-9) / 1e9
    msg = f"d={d} depth={depth}, vmap {n_genomes} x scan {steps}: " + ", ".join(parts) + f" (update {rate:.2f} GFLOP/s)"
    print(msg)
    _report(request, "timing", msg)
