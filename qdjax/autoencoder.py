"""The convolutional autoencoders of TAXONS and STAX, and their training as pure functions.

Both read 64x64x3 frames in [0, 1] (NHWC) and use 4x4 kernels, stride 2, padding 1, SELU
everywhere except the decoder's output (ReLU, so reconstructions are non-negative).

taxons (ICRA 2020, as GPaolo/taxons core/metrics/ae.py builds it): no biases; encoder conv
[32, 128, 128, 64], each Conv -> SELU -> BatchNorm, FC [1024, 256, 10]; decoder FC [256, 512] ->
(4, 4, 32) -> BatchNorm before each transposed conv [64, 32, 32, 3] (4 BatchNorms).
taxons_text: the thesis text's reading (our earlier one): biases, Conv -> BatchNorm -> SELU,
BatchNorm after the first 3 transposed convs.
stax: encoder conv [32, 64, 32, 16] -> linear 256 -> 10 (SELU on the code too, as in the authors'
code); decoder linear 10 -> 256 -> (4, 4, 16) -> transposed conv [32, 64, 32, 3]; biases, no
BatchNorm.

Initialisation (`init`): torch, PyTorch's defaults as both codes (PyTorch) left them: weights
and biases U(-1/sqrt(fan_in), 1/sqrt(fan_in)), with PyTorch's fan_in (a transposed conv's is
out_channels x 16); flax: lecun_normal weights, zero biases (qdjax's earlier default).

The loss is the mean over samples of each frame's mean squared error; the per-frame error is
the surprise. Training is optax Adam (lr 1e-3) over minibatches of 128 drawn from a padded
dataset of render states (frames are rendered on demand) with a mask: padding never reaches the
loss, the gradients or the BatchNorm statistics. `train` runs whole epochs inside one compiled
call, with STAX's validation-based early stopping as an option.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

KINDS = ("taxons", "taxons_text", "stax")
#: Initialisations: torch = PyTorch's defaults (the authors' code), flax = lecun_normal, zero biases.
INITS = ("torch", "flax")
CODE_SIZE = 10
BATCH_SIZE = 128


def _patches(x, k: int, stride: int, pad: int):
    """(B, H, W, C) -> (B, Ho, Wo, k*k*C): every k x k window at `stride` after zero padding."""
    x = jnp.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    ho, wo = (x.shape[1] - k) // stride + 1, (x.shape[2] - k) // stride + 1
    return jnp.concatenate([x[:, dy:dy + stride * (ho - 1) + 1:stride, dx:dx + stride * (wo - 1) + 1:stride]
                            for dy in range(k) for dx in range(k)], axis=-1)


def _conv2d(x, kernel, stride: int, pad: int):
    """Cross-correlation with an HWIO kernel. On a CPU as windows times a matrix: XLA:CPU runs
    convolution gradients 35-100x slower inside loop bodies (where training runs) than outside,
    while slicing and matrix products keep their speed; elsewhere the native convolution."""
    k = kernel.shape[0]
    if jax.default_backend() == "cpu":
        return _patches(x, k, stride, pad) @ kernel.reshape(-1, kernel.shape[-1])
    return jax.lax.conv_general_dilated(x, kernel, (stride, stride), ((pad, pad), (pad, pad)),
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))


def _initializers(init: str, fan_in: int):
    """(kernel_init, bias_init) of one layer. torch: PyTorch's default reset_parameters, i.e.
    kaiming_uniform(a=sqrt(5)) for the weight, which is U(-1/sqrt(fan_in), 1/sqrt(fan_in)), and
    the same bound for the bias; flax: lecun_normal weights and zero biases. `fan_in` is
    PyTorch's (weight.size(1) x kernel area): in_channels x 16 for Conv2d, out_channels x 16 for
    ConvTranspose2d (its weight is (in, out, kh, kw)), in_features for Linear."""
    if init == "flax":
        return nn.initializers.lecun_normal(), nn.initializers.zeros
    bound = 1.0 / np.sqrt(fan_in)

    def uniform(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return uniform, uniform


class Conv(nn.Module):
    """Conv2d(k=4, stride=2, padding=1): halves height and width."""

    features: int
    use_bias: bool = True
    weight_init: str = "torch"  # INITS (not `init`: that is flax.linen.Module.init)

    @nn.compact
    def __call__(self, x):
        kernel_init, bias_init = _initializers(self.weight_init, 16 * x.shape[-1])
        w = self.param("kernel", kernel_init, (4, 4, x.shape[-1], self.features))
        y = _conv2d(x, w, 2, 1)
        return y + self.param("bias", bias_init, (self.features,)) if self.use_bias else y


# Which of the 4 kernel taps output phase p (0: even, 1: odd) applies at input offset d - 1.
_TAP = np.array([[3, 1, -1], [-1, 2, 0]])


class Deconv(nn.Module):
    """PyTorch's ConvTranspose2d(k=4, stride=2, padding=1): doubles height and width.

    Computed as one stride-1 3x3 convolution giving the four output phases as channels, then a
    depth-to-space: exactly the transposed convolution (tested against a scatter reference), with
    the same 4x4 kernel parameters, and no lhs-dilated convolution (slow on XLA:CPU)."""

    features: int
    use_bias: bool = True
    weight_init: str = "torch"

    @nn.compact
    def __call__(self, x):
        cin = x.shape[-1]
        kernel_init, bias_init = _initializers(self.weight_init, 16 * self.features)  # PyTorch: out_channels x 16
        w = self.param("kernel", kernel_init, (4, 4, cin, self.features))
        ky, kx = np.broadcast_arrays(_TAP[:, None, :, None], _TAP[None, :, None, :])  # (py, px, dy, dx)
        used = (ky >= 0) & (kx >= 0)
        k = w[np.maximum(ky, 0), np.maximum(kx, 0)] * used[..., None, None]  # (2, 2, 3, 3, cin, cout)
        y = _conv2d(x, k.transpose(2, 3, 4, 0, 1, 5).reshape(3, 3, cin, 4 * self.features), 1, 1)
        n, h, wd, _ = y.shape
        y = y.reshape(n, h, wd, 2, 2, self.features).transpose(0, 1, 3, 2, 4, 5)
        y = y.reshape(n, 2 * h, 2 * wd, self.features)
        return y + self.param("bias", bias_init, (self.features,)) if self.use_bias else y


class Linear(nn.Module):
    """A fully connected layer (flax.linen.Dense's parameters, PyTorch's Linear initialisation
    with init=torch)."""

    features: int
    use_bias: bool = True
    weight_init: str = "torch"

    @nn.compact
    def __call__(self, x):
        kernel_init, bias_init = _initializers(self.weight_init, x.shape[-1])
        y = x @ self.param("kernel", kernel_init, (x.shape[-1], self.features))
        return y + self.param("bias", bias_init, (self.features,)) if self.use_bias else y


def _norm():
    """PyTorch's BatchNorm2d defaults: momentum 0.1 (flax: 0.9 kept), eps 1e-5, scale 1, bias 0."""
    return nn.BatchNorm(momentum=0.9, epsilon=1e-5)


class TaxonsAE(nn.Module):
    """The ICRA code's ConvAE (GPaolo/taxons core/metrics/ae.py, 8d00ac5d): no layer has a bias;
    encoder Conv -> SELU -> BatchNorm (x4), then Linear -> SELU (x3, the code included); decoder
    Linear -> SELU (x2), reshape, then BatchNorm before each of the 4 transposed convolutions,
    SELU after each but the last (ReLU)."""

    code_size: int = CODE_SIZE
    weight_init: str = "torch"

    def setup(self):
        self.enc_convs = [Conv(f, False, self.weight_init) for f in (32, 128, 128, 64)]
        self.enc_norms = [_norm() for _ in range(4)]
        self.enc_fcs = [Linear(f, False, self.weight_init) for f in (1024, 256, self.code_size)]
        self.dec_fcs = [Linear(f, False, self.weight_init) for f in (256, 512)]
        self.dec_norms = [_norm() for _ in range(4)]
        self.dec_convs = [Deconv(f, False, self.weight_init) for f in (64, 32, 32, 3)]

    def encode(self, x, train: bool = False, mask=None):
        m = None if mask is None else mask[:, None, None, None]
        for conv, norm in zip(self.enc_convs, self.enc_norms):
            x = norm(nn.selu(conv(x)), use_running_average=not train, mask=m)
        x = x.reshape((x.shape[0], -1))
        for fc in self.enc_fcs:
            x = nn.selu(fc(x))
        return x

    def decode(self, z, train: bool = False, mask=None):
        m = None if mask is None else mask[:, None, None, None]
        for fc in self.dec_fcs:
            z = nn.selu(fc(z))
        y = z.reshape((z.shape[0], 4, 4, 32))
        for i, (norm, conv) in enumerate(zip(self.dec_norms, self.dec_convs)):
            y = conv(norm(y, use_running_average=not train, mask=m))
            y = nn.relu(y) if i == 3 else nn.selu(y)
        return y

    def __call__(self, x, train: bool = False, mask=None):
        z = self.encode(x, train, mask)
        return z, self.decode(z, train, mask)


class TaxonsTextAE(nn.Module):
    """autoencoder=taxons_text: the TAXONS AE as the thesis text reads ("a batch normalization
    operation is applied after each convolutional layer") and qdjax had it before: biases,
    Conv -> BatchNorm -> SELU in the encoder, BatchNorm after the decoder's first 3 transposed
    convolutions (3 in all)."""

    code_size: int = CODE_SIZE
    weight_init: str = "torch"

    def setup(self):
        self.enc_convs = [Conv(f, True, self.weight_init) for f in (32, 128, 128, 64)]
        self.enc_norms = [_norm() for _ in range(4)]
        self.enc_fcs = [Linear(f, True, self.weight_init) for f in (1024, 256, self.code_size)]
        self.dec_fcs = [Linear(f, True, self.weight_init) for f in (256, 512)]
        self.dec_convs = [Deconv(f, True, self.weight_init) for f in (64, 32, 32, 3)]
        self.dec_norms = [_norm() for _ in range(3)]

    def encode(self, x, train: bool = False, mask=None):
        m = None if mask is None else mask[:, None, None, None]
        for conv, norm in zip(self.enc_convs, self.enc_norms):
            x = nn.selu(norm(conv(x), use_running_average=not train, mask=m))
        x = x.reshape((x.shape[0], -1))
        for fc in self.enc_fcs:
            x = nn.selu(fc(x))
        return x

    def decode(self, z, train: bool = False, mask=None):
        m = None if mask is None else mask[:, None, None, None]
        for fc in self.dec_fcs:
            z = nn.selu(fc(z))
        y = z.reshape((z.shape[0], 4, 4, 32))
        for i, conv in enumerate(self.dec_convs):
            y = conv(y)
            y = nn.relu(y) if i == 3 else nn.selu(self.dec_norms[i](y, use_running_average=not train, mask=m))
        return y

    def __call__(self, x, train: bool = False, mask=None):
        z = self.encode(x, train, mask)
        return z, self.decode(z, train, mask)


class StaxAE(nn.Module):
    """The STAX code's ConvAE (GPaolo/STAX core/auto_encoders/ae.py, bias=True)."""

    code_size: int = CODE_SIZE
    weight_init: str = "torch"

    def setup(self):
        self.enc_convs = [Conv(f, True, self.weight_init) for f in (32, 64, 32, 16)]
        self.enc_fc = Linear(self.code_size, True, self.weight_init)
        self.dec_fc = Linear(256, True, self.weight_init)
        self.dec_convs = [Deconv(f, True, self.weight_init) for f in (32, 64, 32, 3)]

    def encode(self, x, train: bool = False, mask=None):
        for conv in self.enc_convs:
            x = nn.selu(conv(x))
        return nn.selu(self.enc_fc(x.reshape((x.shape[0], -1))))

    def decode(self, z, train: bool = False, mask=None):
        y = nn.selu(self.dec_fc(z)).reshape((z.shape[0], 4, 4, 16))
        for i, conv in enumerate(self.dec_convs):
            y = conv(y)
            y = nn.relu(y) if i == 3 else nn.selu(y)
        return y

    def __call__(self, x, train: bool = False, mask=None):
        z = self.encode(x, train, mask)
        return z, self.decode(z, train, mask)


MODULES = {"taxons": TaxonsAE, "taxons_text": TaxonsTextAE, "stax": StaxAE}


def make_module(kind: str, init: str = "torch") -> nn.Module:
    """The autoencoder `kind` with initialisation `init` (which only matters to `init_ae`)."""
    if kind not in KINDS:
        raise ValueError(f"autoencoder {kind!r}; valid: {', '.join(KINDS)}")
    if init not in INITS:
        raise ValueError(f"autoencoder init {init!r}; valid: {', '.join(INITS)}")
    return MODULES[kind](weight_init=init)


@flax.struct.dataclass
class AEState:
    params: Any
    batch_stats: Any  # BatchNorm running statistics ({} without BatchNorm)
    opt_state: Any


OPTIMIZER = optax.adam(1e-3)


def init_ae(kind: str, key, init: str = "torch") -> AEState:
    """A freshly initialised autoencoder (`init`: see INITS) with its Adam state."""
    variables = make_module(kind, init).init(key, jnp.zeros((2, 64, 64, 3)))
    params = variables["params"]
    return AEState(params=params, batch_stats=variables.get("batch_stats", {}), opt_state=OPTIMIZER.init(params))


def _variables(s: AEState):
    return {"params": s.params, **({"batch_stats": s.batch_stats} if s.batch_stats else {})}


def frame_errors(frames, reconstructions):
    """Mean squared error of each frame (N,)."""
    return jnp.square(frames - reconstructions).mean(axis=(1, 2, 3))


def encode(kind: str, s: AEState, frames):
    """Codes (N, 10) and reconstruction errors (N,) of frames, in evaluation mode."""
    z, y = make_module(kind).apply(_variables(s), frames, False)
    return z, frame_errors(frames, y)


def reconstruct(kind: str, s: AEState, frames):
    return make_module(kind).apply(_variables(s), frames, False)[1]


def train_step(kind: str, s: AEState, frames, mask):
    """One Adam step on the masked minibatch; returns the new state and the masked mean loss."""
    module = make_module(kind)
    weight = mask.astype(jnp.float32) / jnp.maximum(mask.sum(), 1)

    def loss_fn(params):
        variables = {"params": params, **({"batch_stats": s.batch_stats} if s.batch_stats else {})}
        if s.batch_stats:
            (_, y), updates = module.apply(variables, frames, True, mask, mutable=["batch_stats"])
        else:
            (_, y), updates = module.apply(variables, frames, True, mask), {}
        return (frame_errors(frames, y) * weight).sum(), updates

    (loss, updates), grads = jax.value_and_grad(loss_fn, has_aux=True)(s.params)
    upd, opt_state = OPTIMIZER.update(grads, s.opt_state, s.params)
    params = optax.apply_updates(s.params, upd)
    has_data = mask.any()
    keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(has_data, a, b), new, old)
    return AEState(params=keep(params, s.params), batch_stats=keep(updates.get("batch_stats", s.batch_stats), s.batch_stats),
                   opt_state=keep(opt_state, s.opt_state)), loss


@flax.struct.dataclass
class EarlyStop:
    """STAX's rule: the validation error is compared with the best so far; after `patience`
    consecutive rises the next rise stops training (the authors stop on the 4th rise)."""

    best: jax.Array
    rises: jax.Array


def early_stop_init() -> EarlyStop:
    return EarlyStop(best=jnp.float32(jnp.inf), rises=jnp.int32(0))


def early_stop_update(e: EarlyStop, val_error, patience: int = 3):
    """Returns (state, stop)."""
    rose = val_error > e.best
    stop = rose & (e.rises >= patience)
    return EarlyStop(best=jnp.where(rose, e.best, val_error), rises=jnp.where(rose, e.rises + 1, 0)), stop


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    max_epochs: int
    validation_fraction: float = 0.0  # STAX: 0.2; 0 trains on everything for max_epochs (TAXONS)
    patience: int = 3
    batch_size: int = BATCH_SIZE


def _shuffled(key, mask):
    """Indices with the masked-in entries first, in random order, and their count."""
    order = jnp.argsort(jnp.where(mask, jax.random.uniform(key, mask.shape), 2.0))
    return order, mask.sum(dtype=jnp.int32)


def _batches(order, n, bs: int):
    """Minibatches of the first n entries of `order`: (their number, b -> (indices, valid))."""
    padded = jnp.concatenate([order, jnp.zeros((bs,), order.dtype)])

    def batch(b):
        return jax.lax.dynamic_slice(padded, (b * bs,), (bs,)), (b * bs + jnp.arange(bs)) < n

    return (n + bs - 1) // bs, batch


def train(kind: str, s: AEState, key, render_states, mask, render: Callable, cfg: TrainConfig):
    """Train on the frames of the masked-in render states (N, R). `render` maps (B, R) render
    states to (B, 64, 64, 3) frames. Returns (state, epochs run, last training loss, last
    validation error)."""
    bs = cfg.batch_size
    k_split, k_epochs = jax.random.split(key)
    n_total = mask.sum(dtype=jnp.int32)
    if cfg.validation_fraction > 0:
        order, _ = _shuffled(k_split, mask)
        n_val = (n_total * cfg.validation_fraction).astype(jnp.int32)
        rank = jnp.zeros(mask.shape, jnp.int32).at[order].set(jnp.arange(mask.shape[0], dtype=jnp.int32))
        val_mask = mask & (rank < n_val)
        train_mask = mask & ~val_mask
    else:
        train_mask, val_mask = mask, jnp.zeros_like(mask)
    n_val = val_mask.sum(dtype=jnp.int32)
    n_val_batches, val_batch = _batches(jnp.argsort(~val_mask, stable=True), n_val, bs)

    def epoch(s, key):
        n_batches, batch = _batches(*_shuffled(key, train_mask), bs)

        def body(b, carry):
            s, total = carry
            idx, valid = batch(b)
            s, loss = train_step(kind, s, render(render_states[idx]), valid)
            return s, total + loss * valid.sum()

        s, total = jax.lax.fori_loop(0, n_batches, body, (s, jnp.float32(0)))
        return s, total / jnp.maximum(train_mask.sum(), 1)

    def validation_error(s):
        def body(b, total):
            idx, valid = val_batch(b)
            return total + jnp.where(valid, encode(kind, s, render(render_states[idx]))[1], 0.0).sum()

        return jax.lax.fori_loop(0, n_val_batches, body, jnp.float32(0)) / jnp.maximum(n_val, 1)

    def cond(c):
        s, e, stopped, epochs, loss, val, key = c
        return (epochs < cfg.max_epochs) & ~stopped & (n_total > 0)

    def step(c):
        s, e, stopped, epochs, loss, val, key = c
        key, k = jax.random.split(key)
        s, loss = epoch(s, k)
        epochs = epochs + 1
        if cfg.validation_fraction > 0:
            val = validation_error(s)
            # Validation starts from the second epoch, as in the authors' loop.
            new_e, stop = early_stop_update(e, val, cfg.patience)
            e = jax.tree.map(lambda a, b: jnp.where(epochs > 1, a, b), new_e, e)
            stopped = stop & (epochs > 1)
        return s, e, stopped, epochs, loss, val, key

    init = (s, early_stop_init(), jnp.bool_(False), jnp.int32(0), jnp.float32(0), jnp.float32(0), k_epochs)
    s, _, _, epochs, loss, val, _ = jax.lax.while_loop(cond, step, init)
    return s, epochs, loss, val


def training_chunks(n: int) -> list[int]:
    """STAX's schedule: train after exploration chunks 1, 3, 6, 10, 15, ... (the interval starts
    at 1 and grows by 1 after each training), up to chunk n."""
    out, chunk, interval = [], 0, 1
    while chunk + interval <= n:
        chunk += interval
        out.append(chunk)
        interval += 1
    return out


def count_params(tree) -> int:
    return sum(int(x.size) for x in jax.tree.leaves(tree))
