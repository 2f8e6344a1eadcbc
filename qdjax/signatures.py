"""Truncated path signatures and log-signatures in jax.numpy (the thesis' Signatures chapter).

This module owns the mathematics only: the signature transform of a piecewise-linear path
x: [0, T] -> R^d, truncated at depth K, computed in batch from a stored path or online, one
increment at a time, inside a ``lax.scan`` that never stores the trajectory.  Definitions: level
k of the signature holds the d^k iterated integrals S^{i_1...i_k} = int_{t_1<...<t_k} dx^{i_1}...dx^{i_k}
(letters 0..d-1 here, 1..d in the thesis); ``signature(path, K)`` returns levels 1..K concatenated,
``(d^{K+1} - d) / (d - 1)`` numbers without the leading 1, each level's words in lexicographic order
with the first letter most significant (flat index of word (i_1..i_k) = sum_j i_j d^{k-j} after the
offset d + ... + d^{k-1}), as ``iisignature.sig`` and esig order them.  Each linear segment with
increment D contributes exp(D) = sum_k D^{(x)k} / k!, and segments are joined by Chen's identity
S(x * y) = S(x) (x) S(y); the online update multiplies by exp(D) level by level in Horner form,
never forming a product of two general signatures.  The log-signature is log(S) = sum_n
(-1)^{n+1} (S - 1)^n / n in the truncated tensor algebra, written in the Lyndon basis exactly as
``iisignature.logsig`` gives it by default (``prepare(d, K)``, basis 'Lyndon'): the coefficients
c_w of log(S) = sum_w c_w P_w, where P_w is the Lie bracket of the standard factorisation of the
Lyndon word w (w = uv with v its longest proper Lyndon suffix, P_w = [P_u, P_v]), Lyndon words
ordered by length, then lexicographically.  Since P_w = w + (lexicographically larger words), the
c_w come from the Lyndon-word coefficients of log(S) by one unitriangular solve per level,
precomputed exactly in integers.  Own implementation rather than signax 0.2.1 (pure JAX; on jax
0.10 its signature gives the same numbers and its per-step update is this same Horner scheme):
signax needs equinox and jaxtyping, has had no release since September 2023, and its
``logsignature`` is not iisignature's (it returns the Lyndon words' coefficients in log(S), without
the solve), while the part we need is a few dozen lines of jax.numpy.
"""
from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

Word = tuple[int, ...]
Levels = tuple[jax.Array, ...]  # the online state: level k of shape (..., d, ..., d), k axes

__all__ = [
    "signature_size",
    "log_signature_size",
    "lyndon_words",
    "word_index",
    "signature",
    "signature_init",
    "signature_update",
    "signature_flatten",
    "signature_combine",
    "tensor_log",
    "signature_to_log",
    "log_signature",
]


# --------------------------------------------------------------------------------------------
# sizes and words (plain Python)


def signature_size(d: int, depth: int) -> int:
    """Number of signature terms of a d-dimensional path at this depth, the leading 1 excluded."""
    _check(d, depth)
    return sum(d**k for k in range(1, depth + 1))


def _mobius(n: int) -> int:
    result, p = 1, 2
    while p * p <= n:
        if n % p == 0:
            n //= p
            if n % p == 0:
                return 0
            result = -result
        p += 1
    return -result if n > 1 else result


def log_signature_size(d: int, depth: int) -> int:
    """Number of Lyndon words of length 1..depth over d letters (Witt's formula)."""
    _check(d, depth)
    return sum(
        sum(_mobius(m) * d ** (k // m) for m in range(1, k + 1) if k % m == 0) // k for k in range(1, depth + 1)
    )


@functools.cache
def lyndon_words(d: int, depth: int) -> tuple[Word, ...]:
    """Lyndon words of length 1..depth over letters 0..d-1, by length, then lexicographically."""
    _check(d, depth)
    words: list[Word] = []
    w = [-1]
    while w:  # Duval's algorithm: every Lyndon word of length <= depth, in lexicographic order
        w[-1] += 1
        words.append(tuple(w))
        m = len(w)
        while len(w) < depth:
            w.append(w[len(w) - m])
        while w and w[-1] == d - 1:
            w.pop()
    return tuple(sorted(words, key=lambda u: (len(u), u)))


def word_index(word: Sequence[int], d: int) -> int:
    """Position of a word (letters 0..d-1) in the output of ``signature`` / ``tensor_log``."""
    k = len(word)
    if k == 0 or any(not 0 <= a < d for a in word):
        raise ValueError(f"word {tuple(word)} is not a non-empty word over letters 0..{d - 1}")
    offset = sum(d**j for j in range(1, k))
    return offset + sum(a * d ** (k - 1 - j) for j, a in enumerate(word))


def _check(d: int, depth: int) -> None:
    if int(d) != d or d < 1 or int(depth) != depth or depth < 1:
        raise ValueError(f"need integers d >= 1 and depth >= 1, got d={d}, depth={depth}")


def _is_lyndon(w: Word) -> bool:
    return all(w < w[i:] for i in range(1, len(w)))


def _standard_factorisation(w: Word) -> tuple[Word, Word]:
    for i in range(1, len(w)):  # the longest proper suffix that is a Lyndon word
        if _is_lyndon(w[i:]):
            return w[:i], w[i:]
    raise ValueError(f"{w} has no proper Lyndon suffix")


@functools.cache
def _bracket_expansion(w: Word) -> dict[Word, int]:
    """P_w expanded in words: integer coefficients."""
    if len(w) == 1:
        return {w: 1}
    u, v = _standard_factorisation(w)
    pu, pv = _bracket_expansion(u), _bracket_expansion(v)
    out: dict[Word, int] = {}
    for a, ca in pu.items():
        for b, cb in pv.items():
            out[a + b] = out.get(a + b, 0) + ca * cb
            out[b + a] = out.get(b + a, 0) - ca * cb
    return {k: c for k, c in out.items() if c}


def _bracket_string(w: Word) -> str:
    """P_w as iisignature's ``basis`` writes it (letters 1..d), e.g. '[1,[1,2]]'."""
    if len(w) == 1:
        return str(w[0] + 1)
    u, v = _standard_factorisation(w)
    return f"[{_bracket_string(u)},{_bracket_string(v)}]"


@functools.cache
def _lyndon_projection(d: int, k: int) -> tuple[np.ndarray, np.ndarray | None]:
    """For level k: the level-local indices of its Lyndon words, and the inverse of
    M[i, j] = coefficient of Lyndon word w_j in P_{w_i} (None where M is the identity)."""
    words = [w for w in lyndon_words(d, k) if len(w) == k]
    idx = np.array([word_index(w, d) - word_index((0,) * k, d) for w in words], dtype=np.int64)
    m = np.array([[_bracket_expansion(wi).get(wj, 0) for wj in words] for wi in words], dtype=np.int64)
    m = m.reshape(len(words), len(words))
    if not (np.all(np.diag(m) == 1) and np.all(np.tril(m, -1) == 0)):
        raise AssertionError(f"P_w is not w plus larger words at d={d}, level {k}")
    if np.array_equal(m, np.eye(len(words), dtype=np.int64)):
        return idx, None
    # M = I + N with N strictly upper triangular (nilpotent): M^{-1} = sum_p (-N)^p, exact in integers
    n = m - np.eye(len(words), dtype=np.int64)
    inv, power = np.eye(len(words), dtype=np.int64), np.eye(len(words), dtype=np.int64)
    for _ in range(len(words)):
        power = -power @ n
        inv = inv + power
    if not np.array_equal(inv @ m, np.eye(len(words), dtype=np.int64)):
        raise AssertionError("Lyndon projection inverse is wrong")
    return idx, inv.astype(np.float64)


def _update_flops(d: int, depth: int) -> int:
    """Floating-point operations of one ``signature_update`` (multiplies, adds and divides)."""
    flops = (depth - 1) * d  # D / j for j = 2..depth
    for k in range(1, depth + 1):
        flops += d + sum(2 * d**i for i in range(2, k + 1))
    return flops


# --------------------------------------------------------------------------------------------
# tensor-algebra helpers on per-level arrays: level k has shape (..., d, ..., d), k trailing axes


def _levels(flat: jax.Array, d: int, depth: int) -> Levels:
    out, o = [], 0
    for k in range(1, depth + 1):
        out.append(flat[..., o : o + d**k].reshape(*flat.shape[:-1], *(d,) * k))
        o += d**k
    return tuple(out)


def _flat(levels: Sequence[jax.Array]) -> jax.Array:
    """Row-major flattening of each level: lexicographic words, first letter most significant."""
    return jnp.concatenate([lv.reshape(*lv.shape[: lv.ndim - k], -1) for k, lv in enumerate(levels, 1)], axis=-1)


def _dim_from_size(n: int, depth: int) -> int:
    d = 1
    while signature_size(d, depth) < n:
        d += 1
    if signature_size(d, depth) != n:
        raise ValueError(f"{n} terms is no signature size at depth {depth}")
    return d


def _outer(a: jax.Array, i: int, b: jax.Array, j: int) -> jax.Array:
    """Level i (x) level j -> level i + j (words concatenate, a's letters first)."""
    return jnp.expand_dims(a, tuple(range(-j, 0))) * jnp.expand_dims(b, tuple(range(-(i + j), -j)))


def _mul(a0, a: Levels, b0, b: Levels, depth: int) -> Levels:
    """Levels 1..depth of (a0 + a) (x) (b0 + b); a0, b0 Python scalars or None for zero."""
    out = []
    for k in range(1, depth + 1):
        terms = [_outer(a[i - 1], i, b[k - i - 1], k - i) for i in range(1, k)]
        if a0 is not None:
            terms.append(b[k - 1] if a0 == 1 else a0 * b[k - 1])
        if b0 is not None:
            terms.append(a[k - 1] if b0 == 1 else b0 * a[k - 1])
        out.append(functools.reduce(jnp.add, terms) if terms else jnp.zeros_like(a[k - 1]))
    return tuple(out)


def _exp_update(levels: Levels, delta: jax.Array, depth: int) -> Levels:
    """Levels of S (x) exp(delta): new S_k = sum_j S_{k-j} (x) delta^{(x)j} / j!, by Horner:
    B = delta / k + S_1, then B = B (x) (delta / (k - i + 1)) + S_i for i = 2..k."""
    scaled = [delta] + [delta / j for j in range(2, depth + 1)]
    new = []
    for k in range(1, depth + 1):
        b = scaled[k - 1] + levels[0]
        for i in range(2, k + 1):
            b = _outer(b, i - 1, scaled[k - i], 1) + levels[i - 1]
        new.append(b)
    return tuple(new)


def _floating(x) -> jax.Array:
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.float32)


# --------------------------------------------------------------------------------------------
# public API


def signature_init(d: int, depth: int, batch_shape: Sequence[int] = (), dtype=jnp.float32) -> Levels:
    """The online state of a one-point path: the signature without its leading 1, all zeros, as a
    tuple of levels, level k of shape batch_shape + (d,) * k (``signature_flatten`` makes it the
    flat vector of ``signature``).  Levels kept as k-axis arrays make the vmapped update about
    2-2.4 times as fast on a CPU for d = 3 as a flat vector (whose per-step reshapes XLA copies),
    and within the noise of it for d = 2 (vmap 200 x scan 2000, depth 5)."""
    _check(d, depth)
    return tuple(jnp.zeros((*batch_shape, *(d,) * k), dtype) for k in range(1, depth + 1))


@functools.partial(jax.jit, static_argnames=("depth",))
def signature_update(state: Levels, increment: jax.Array, depth: int) -> Levels:
    """S <- S (x) exp(increment) (Chen's identity for one more linear segment).

    state is the signature so far as ``signature_init`` makes it (a tuple of ``depth`` levels,
    level k of shape (..., d, ..., d)); increment (..., d) is x_{t+1} - x_t; leading axes
    broadcast.  A zero increment returns the state unchanged, bit for bit.  Cost per step
    (multiplies, adds, divides): 226 flops for d = 2 and 1071 for d = 3 at depth 5 (sum over
    levels k of d + sum_{i=2..k} 2 d^i, plus (K-1) d divides), against 62 / 363 numbers of state.
    """
    increment = _floating(increment)
    d = increment.shape[-1]
    if not isinstance(state, (tuple, list)) or len(state) != depth:
        raise ValueError(f"state must be the tuple of {depth} levels that signature_init makes")
    batch = jnp.broadcast_shapes(increment.shape[:-1], *(lv.shape[: lv.ndim - k] for k, lv in enumerate(state, 1)))
    levels = []
    for k, lv in enumerate(state, 1):
        if lv.shape[lv.ndim - k :] != (d,) * k:
            raise ValueError(f"level {k} of the state has shape {lv.shape}; d={d} needs {k} trailing axes of {d}")
        levels.append(jnp.broadcast_to(lv.astype(increment.dtype), (*batch, *(d,) * k)))
    return _exp_update(tuple(levels), jnp.broadcast_to(increment, (*batch, d)), depth)


def signature_flatten(state: Levels) -> jax.Array:
    """The online state as the flat vector (..., signature_size(d, depth)) of ``signature``."""
    return _flat(state)


@functools.partial(jax.jit, static_argnames=("depth",))
def signature(path: jax.Array, depth: int) -> jax.Array:
    """Truncated signature (..., signature_size(d, depth)) of the piecewise-linear path
    (..., T, d), leading 1 excluded (a one-point path gives zeros); batched over leading axes."""
    path = _floating(path)
    if path.ndim < 2:
        raise ValueError(f"path must be (..., T, d), got shape {path.shape}")
    d = path.shape[-1]
    increments = jnp.moveaxis(jnp.diff(path, axis=-2), -2, 0)  # (T-1, ..., d)
    init = signature_init(d, depth, path.shape[:-2], path.dtype)
    return _flat(lax.scan(lambda s, dx: (_exp_update(s, dx, depth), None), init, increments)[0])


@functools.partial(jax.jit, static_argnames=("depth",))
def signature_combine(sig_a: jax.Array, sig_b: jax.Array, depth: int) -> jax.Array:
    """Chen's product: the signature of path a followed by path b (b translated to start where a
    ends) from their signatures (..., n_terms), leading 1s implicit.  Costs a full tensor product;
    to extend a signature by one segment use ``signature_update``."""
    sig_a, sig_b = jnp.broadcast_arrays(_floating(sig_a), _floating(sig_b))
    d = _dim_from_size(sig_a.shape[-1], depth)
    return _flat(_mul(1, _levels(sig_a, d, depth), 1, _levels(sig_b, d, depth), depth))


@functools.partial(jax.jit, static_argnames=("depth",))
def tensor_log(sig: jax.Array, depth: int) -> jax.Array:
    """log of 1 + sig in the truncated tensor algebra, expanded on all words (same layout as
    ``signature``; iisignature's ``logsig(..., 'X')``)."""
    sig = _floating(sig)
    x = _levels(sig, _dim_from_size(sig.shape[-1], depth), depth)
    # log(1 + x) = x (x) (c_1 + x (x) (c_2 + ... + x (x) c_K)), c_n = (-1)^{n+1} / n
    r0, r = (-1.0) ** (depth + 1) / depth, tuple(jnp.zeros_like(lv) for lv in x)
    for n in range(depth - 1, 0, -1):
        r = _mul(None, x, r0, r, depth)
        r0 = (-1.0) ** (n + 1) / n
    return _flat(_mul(None, x, r0, r, depth))


@functools.partial(jax.jit, static_argnames=("depth",))
def signature_to_log(sig: jax.Array | Levels, depth: int) -> jax.Array:
    """Log-signature (..., log_signature_size(d, depth)) in the Lyndon basis from a signature:
    the flat vector (..., signature_size(d, depth)) or the online accumulator's state."""
    sig = _floating(_flat(sig) if isinstance(sig, (tuple, list)) else sig)
    d = _dim_from_size(sig.shape[-1], depth)
    logs = tensor_log(sig, depth)
    out, o = [], 0
    for k in range(1, depth + 1):
        idx, inv = _lyndon_projection(d, k)
        coeffs = logs[..., o + idx]
        o += d**k
        if inv is not None:  # c = l M^{-1}: c_i = sum_j l_j inv[j, i]
            coeffs = jnp.matmul(coeffs, jnp.asarray(inv, sig.dtype), precision=lax.Precision.HIGHEST)
        out.append(coeffs)
    return jnp.concatenate(out, axis=-1)


def log_signature(path: jax.Array, depth: int) -> jax.Array:
    """Truncated log-signature (..., log_signature_size(d, depth)) of the path (..., T, d) in the
    Lyndon basis, in iisignature's order and normalisation (``logsig(path, prepare(d, depth))``)."""
    return signature_to_log(signature(path, depth), depth)
