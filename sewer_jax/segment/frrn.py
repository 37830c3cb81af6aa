"""Full-Resolution Residual Network (FRRN, Pohlen et al., CVPR 2017) in Flax NNX.

Two streams run side by side. The *residual stream* ``z`` stays at full resolution with few
channels (16 here) and carries precise localisation; the *pooling stream* ``y`` goes down to
1/16 and back up like an encoder–decoder and carries recognition. They meet in every
full-resolution residual unit (FRRU)::

    zp = maxpool(z, factor)                         # the residual stream at y's level
    h  = relu(bn(conv3x3(relu(bn(conv3x3([y, zp]))))))   # two conv-BN-ReLU, no conv bias
    y' = h
    z' = z + upsample_nearest(conv1x1(h), factor)   # 1x1 projection (with bias) back into z

Layout (FRRN-A's, with the sewer paper's halved widths: ``base_filters`` = 24, 16 residual
lanes, ``frrus_per_level`` = 3 everywhere, nine classes):

    stem        5x5 conv-BN-ReLU to b, 3 residual units (RU) at b, 1x1 conv -> z (16 lanes)
    encoder     /2: 2b   /4: 4b   /8: 8b   /16: 8b       (y max-pooled by 2 between levels)
    decoder     /8: 4b   /4: 4b   /2: 2b                 (y nearest-upsampled by 2)
    head        upsample y, concatenate z, 3 RUs at b (the first projects), 1x1 classifier

i.e. 24, 48, 96, 192, 192, 96, 96, 48, 24 filters for b = 24. A residual unit is
``x + bn(conv(relu(bn(conv(x)))))`` (a 1x1 projection on the shortcut where widths differ).

Wrap-around: the columns of an unrolled pipe image go around the circumference, so column 0
and column W-1 are neighbours. With ``wrap=True`` every convolution pads the column axis
circularly (``jnp.pad(mode='wrap')`` + VALID there) and the row axis (along the pipe) with
zeros; ``nnx.Conv(padding='CIRCULAR')`` would wrap the rows too. Pooling and upsampling use
non-overlapping windows that tile the image exactly (H and W are multiples of
:attr:`FRRN.total_stride`), so they need no padding. The network is then equivariant to a
circular column shift by any multiple of the total stride (16).

Batch normalisation uses running averages with rate 0.1 (flax ``momentum=0.9``, as Pohlen's
code); ``model.train()`` / ``model.eval()`` switch between batch and running statistics.
With ``per_image_statistics=True`` every batch norm instead normalises each image by its own
mean and variance over rows and columns, in training and in inference alike (its learnt scale
and shift as before; training still keeps the running averages current). Trained on one or two
images a step, the network learns to expect its own image's statistics: the running averages
of a few hundred such steps describe no single image, and inference with them loses much of
what the batches reached (RESULTS, "Per-image statistics"). An image's labels then also never
depend on the other images of its batch. The option holds no weights: one set of weights runs
either way.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

# (filters as a multiple of base_filters, downsampling factor) of each FRRU level.
ENCODER_LEVELS = ((2, 2), (4, 4), (8, 8), (8, 16))
DECODER_LEVELS = ((4, 8), (4, 4), (2, 2))
STEM_RESIDUAL_UNITS = 3
HEAD_RESIDUAL_UNITS = 3
BN_MOMENTUM = 0.9  # running average rate 0.1
# Constructor arguments that change how the weights are used, not which exist.
WEIGHTLESS_OPTIONS = ("wrap", "per_image_statistics")


def host_normal(stddev: float | None = None) -> nnx.Initializer:
    """A normal kernel initialiser drawn with NumPy from the nnx key (He's std if None).

    XLA:CPU compiles every ``jax.random.normal`` shape anew (≈ 2 s each here), which made
    building the ~130-layer network take 40 s; NumPy draws all of it in well under a second.
    The draw is still seeded by ``nnx.Rngs``, so the same seed gives the same network.
    Construction must therefore be eager (not under ``jit`` / ``eval_shape``).
    """

    def init(key: jax.Array, shape, dtype=jnp.float32) -> jax.Array:
        seed = np.asarray(jax.random.key_data(key)).ravel().tolist()
        std = stddev if stddev is not None else math.sqrt(2.0 / math.prod(shape[:-1]))
        draw = np.random.default_rng(seed).standard_normal(shape, dtype=np.float32)
        return jnp.asarray(draw * np.float32(std), dtype)

    return init


def max_pool(x: jax.Array, factor: int) -> jax.Array:
    """Max over non-overlapping ``factor`` x ``factor`` windows of ``[B, H, W, C]``."""
    if factor == 1:
        return x
    b, h, w, c = x.shape
    return x.reshape(b, h // factor, factor, w // factor, factor, c).max(axis=(2, 4))


def upsample(x: jax.Array, factor: int) -> jax.Array:
    """Nearest-neighbour upsampling of ``[B, H, W, C]`` by ``factor`` on both spatial axes."""
    if factor == 1:
        return x
    b, h, w, c = x.shape
    x = jnp.broadcast_to(x[:, :, None, :, None, :], (b, h, factor, w, factor, c))
    return x.reshape(b, h * factor, w * factor, c)


class WallConv(nnx.Module):
    """A stride-1 ``k`` x ``k`` convolution that keeps H x W, circular around the pipe.

    With ``wrap`` the column axis is padded circularly and the row axis with zeros; without,
    both with zeros (an ordinary 'SAME' convolution).
    """

    def __init__(self, in_channels: int, out_channels: int, kernel: int, *, wrap: bool,
                 use_bias: bool, rngs: nnx.Rngs,
                 kernel_init: nnx.Initializer | None = None):
        self.half = kernel // 2
        self.wrap = wrap
        row_pad = (self.half, self.half)
        col_pad = (0, 0) if wrap else row_pad
        self.conv = nnx.Conv(in_channels, out_channels, (kernel, kernel),
                             padding=(row_pad, col_pad), use_bias=use_bias,
                             kernel_init=kernel_init or host_normal(), rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        if self.wrap and self.half:
            x = jnp.pad(x, ((0, 0), (0, 0), (self.half, self.half), (0, 0)), mode="wrap")
        return self.conv(x)


class WallBatchNorm(nnx.BatchNorm):
    """``nnx.BatchNorm`` (momentum 0.9) that may normalise each image by its own statistics.

    With ``per_image`` the mean and variance come from the image's own rows and columns,
    whatever the mode; in training mode the running averages are still updated from the
    batch, as plain batch norm does, so the same weights can also run with them.
    """

    def __init__(self, features: int, *, per_image: bool = False, rngs: nnx.Rngs):
        super().__init__(features, momentum=BN_MOMENTUM, rngs=rngs)
        self.per_image = per_image

    def __call__(self, x: jax.Array) -> jax.Array:
        if not self.per_image:
            return super().__call__(x)
        if not self.use_running_average:
            super().__call__(x)  # only for its update of the running averages
        mean = x.mean(axis=(1, 2), keepdims=True)
        variance = jnp.square(x - mean).mean(axis=(1, 2), keepdims=True)
        y = (x - mean) * jax.lax.rsqrt(variance + self.epsilon)
        return y * self.scale[...] + self.bias[...]


class ConvBNReLU(nnx.Module):
    """conv (no bias: BN follows) -> batch norm -> ReLU."""

    def __init__(self, in_channels: int, out_channels: int, kernel: int = 3, *, wrap: bool,
                 per_image: bool = False, rngs: nnx.Rngs):
        self.conv = WallConv(in_channels, out_channels, kernel, wrap=wrap, use_bias=False,
                             rngs=rngs)
        self.norm = WallBatchNorm(out_channels, per_image=per_image, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        return jax.nn.relu(self.norm(self.conv(x)))


class ResidualUnit(nnx.Module):
    """``shortcut(x) + bn(conv3x3(relu(bn(conv3x3(x)))))``; shortcut is a 1x1 projection
    (no bias) when the widths differ, else the identity."""

    def __init__(self, in_channels: int, out_channels: int, *, wrap: bool,
                 per_image: bool = False, rngs: nnx.Rngs):
        self.first = ConvBNReLU(in_channels, out_channels, wrap=wrap, per_image=per_image,
                                rngs=rngs)
        self.second = WallConv(out_channels, out_channels, 3, wrap=wrap, use_bias=False,
                               rngs=rngs)
        self.second_norm = WallBatchNorm(out_channels, per_image=per_image, rngs=rngs)
        self.projection = (WallConv(in_channels, out_channels, 1, wrap=wrap, use_bias=False,
                                    rngs=rngs) if in_channels != out_channels else None)

    def __call__(self, x: jax.Array) -> jax.Array:
        shortcut = x if self.projection is None else self.projection(x)
        return shortcut + self.second_norm(self.second(self.first(x)))


class FRRU(nnx.Module):
    """One full-resolution residual unit: ``(y, z) -> (y', z')`` at downsampling ``factor``."""

    def __init__(self, pooling_channels: int, out_channels: int, residual_channels: int,
                 factor: int, *, wrap: bool, per_image: bool = False, rngs: nnx.Rngs):
        self.factor = factor
        self.first = ConvBNReLU(pooling_channels + residual_channels, out_channels, wrap=wrap,
                                per_image=per_image, rngs=rngs)
        self.second = ConvBNReLU(out_channels, out_channels, wrap=wrap, per_image=per_image,
                                 rngs=rngs)
        self.to_residual = WallConv(out_channels, residual_channels, 1, wrap=wrap,
                                    use_bias=True, rngs=rngs)

    def __call__(self, y: jax.Array, z: jax.Array) -> tuple[jax.Array, jax.Array]:
        h = jnp.concatenate([y, max_pool(z, self.factor)], axis=-1)
        h = self.second(self.first(h))
        return h, z + upsample(self.to_residual(h), self.factor)


class FRRN(nnx.Module):
    """FRRN-A layout with configurable widths: ``[B, H, W, C]`` -> logits ``[B, H, W, classes]``.

    H runs along the pipe, W around it; both must be multiples of :attr:`total_stride`.
    """

    total_stride = max(factor for _, factor in ENCODER_LEVELS)

    def __init__(self, *, num_classes: int = 9, in_channels: int = 3, wrap: bool = True,
                 base_filters: int = 24, residual_filters: int = 16, frrus_per_level: int = 3,
                 per_image_statistics: bool = False, rngs: nnx.Rngs):
        b, r = base_filters, residual_filters
        self.wrap = wrap
        self.per_image_statistics = per_image_statistics
        layer_options = {"wrap": wrap, "per_image": per_image_statistics}
        self.stem = ConvBNReLU(in_channels, b, 5, **layer_options, rngs=rngs)
        self.stem_units = nnx.List([ResidualUnit(b, b, **layer_options, rngs=rngs)
                                    for _ in range(STEM_RESIDUAL_UNITS)])
        self.to_residual = WallConv(b, r, 1, wrap=wrap, use_bias=True, rngs=rngs)

        levels, channels = [], b
        for multiple, factor in ENCODER_LEVELS + DECODER_LEVELS:
            units = []
            for _ in range(frrus_per_level):
                units.append(FRRU(channels, multiple * b, r, factor, **layer_options, rngs=rngs))
                channels = multiple * b
            levels.append(nnx.List(units))
        self.levels = nnx.List(levels)
        self.factors = tuple(factor for _, factor in ENCODER_LEVELS + DECODER_LEVELS)

        head = [ResidualUnit(channels + r, b, **layer_options, rngs=rngs)]
        head += [ResidualUnit(b, b, **layer_options, rngs=rngs)
                 for _ in range(HEAD_RESIDUAL_UNITS - 1)]
        self.head_units = nnx.List(head)
        # Small initial logits: the first losses are near log(classes), not ~20 (the
        # residual stream's sum of projections reaches the head through a 1x1 shortcut).
        self.classifier = WallConv(b, num_classes, 1, wrap=wrap, use_bias=True, rngs=rngs,
                                   kernel_init=host_normal(0.01))

    def __call__(self, x: jax.Array) -> jax.Array:
        s = self.total_stride
        if x.ndim != 4 or x.shape[1] % s or x.shape[2] % s:
            raise ValueError(f"FRRN expects [B, H, W, C] with H and W multiples of {s}, "
                             f"got shape {tuple(x.shape)}")
        y = self.stem(x)
        for unit in self.stem_units:
            y = unit(y)
        z = self.to_residual(y)
        factor = 1
        for level_factor, units in zip(self.factors, self.levels):
            y = max_pool(y, level_factor // factor) if level_factor > factor \
                else upsample(y, factor // level_factor)
            factor = level_factor
            for unit in units:
                y, z = unit(y, z)
        y = jnp.concatenate([upsample(y, factor), z], axis=-1)
        for unit in self.head_units:
            y = unit(y)
        return self.classifier(y)


def with_options(model: FRRN, architecture: dict, **options) -> FRRN:
    """``model`` (an FRRN built with ``architecture``) with other :data:`WEIGHTLESS_OPTIONS`:
    the same weights and statistics in an FRRN rebuilt with ``options``, in eval mode."""
    unknown = set(options) - set(WEIGHTLESS_OPTIONS)
    if unknown:
        raise ValueError(f"{sorted(unknown)} change the weights; only {WEIGHTLESS_OPTIONS} "
                         "can be changed on a trained model")
    rebuilt = FRRN(**{**architecture, **options}, rngs=nnx.Rngs(0))
    nnx.update(rebuilt, nnx.state(model))
    rebuilt.eval()
    return rebuilt


def parameter_count(model: nnx.Module) -> int:
    """Trainable parameters (batch-norm running statistics excluded)."""
    return sum(math.prod(p.shape) for p in jax.tree.leaves(nnx.state(model, nnx.Param)))


def layer_table(model: FRRN) -> list[dict]:
    """One row per convolution and batch norm: path, kind, shape, parameters, scale.

    The path names the block (``levels/3/1/first/conv`` = level 3, FRRU 1, first conv);
    ``scale`` is the downsampling factor the layer works at (1 = full resolution).
    """
    rows = []
    for path, module in nnx.iter_modules(model):
        if isinstance(module, (nnx.Conv, nnx.BatchNorm)):
            scale = model.factors[int(path[1])] if path[0] == "levels" else 1
            params = jax.tree.leaves(nnx.state(module, nnx.Param))
            shape = tuple(module.kernel.shape) if isinstance(module, nnx.Conv) \
                else (module.num_features,)
            rows.append({"path": "/".join(str(p) for p in path),
                         "kind": "conv" if isinstance(module, nnx.Conv) else "batchnorm",
                         "shape": shape,
                         "params": sum(math.prod(p.shape) for p in params), "scale": scale})
    # nnx lists attributes alphabetically; a stable sort by block restores the data flow.
    order = ("stem", "stem_units", "to_residual", "levels", "head_units", "classifier")
    return sorted(rows, key=lambda row: order.index(row["path"].split("/")[0]))
