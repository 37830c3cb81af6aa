"""FRRN layers, shapes, parameter count, wrap-around equivariance and the losses."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from sewer_jax.segment.frrn import (DECODER_LEVELS, ENCODER_LEVELS, FRRN, FRRU,
                                    WallBatchNorm, WallConv, layer_table, max_pool,
                                    parameter_count, upsample)
from sewer_jax.segment.loss import bootstrapped_cross_entropy, cross_entropy

TINY = dict(base_filters=4, residual_filters=2, frrus_per_level=1)


def expected_parameters(classes=9, cin=3, b=24, r=16, n=3) -> int:
    """The FRRN-A layout counted by hand from the paper's description (not from the code)."""
    conv = lambda k, i, o, bias=False: k * k * i * o + (o if bias else 0)  # noqa: E731
    bn = lambda c: 2 * c  # noqa: E731  scale and offset
    ru = lambda i, o: conv(3, i, o) + bn(o) + conv(3, o, o) + bn(o) + (conv(1, i, o) if i != o else 0)  # noqa: E731,E501
    total = conv(5, cin, b) + bn(b) + 3 * ru(b, b) + conv(1, b, r, True)
    channels = b
    for multiple, _ in ENCODER_LEVELS + DECODER_LEVELS:
        for _ in range(n):
            out = multiple * b
            total += conv(3, channels + r, out) + bn(out) + conv(3, out, out) + bn(out)
            total += conv(1, out, r, True)
            channels = out
    total += ru(channels + r, b) + 2 * ru(b, b) + conv(1, b, classes, True)
    return total


@pytest.fixture(scope="module")
def tiny_models():
    models = {wrap: FRRN(**TINY, wrap=wrap, rngs=nnx.Rngs(3)) for wrap in (True, False)}
    for model in models.values():
        model.eval()
    return models


@pytest.fixture(scope="module")
def tiny_forward(tiny_models):
    return {wrap: nnx.jit(lambda m, x: m(x)) for wrap in tiny_models}


def test_parameter_count_matches_the_hand_count_of_the_paper_variant():
    model = FRRN(rngs=nnx.Rngs(0))
    assert parameter_count(model) == expected_parameters()
    assert 4e6 < parameter_count(model) < 7e6  # the paper variant: ≈ 4-6M by the reading
    table = layer_table(model)
    assert sum(row["params"] for row in table) == parameter_count(model)
    assert table[0]["path"].startswith("stem") and table[-1]["path"].startswith("classifier")
    assert {row["scale"] for row in table} == {1, 2, 4, 8, 16}
    assert FRRN.total_stride == 16


def test_frru_shapes_and_residual_update():
    unit = FRRU(8, 12, 4, 4, wrap=True, rngs=nnx.Rngs(0))
    y = jnp.ones((2, 4, 8, 8))
    z = jnp.asarray(np.random.default_rng(0).standard_normal((2, 16, 32, 4)), jnp.float32)
    y2, z2 = unit(y, z)
    assert y2.shape == (2, 4, 8, 12) and z2.shape == z.shape
    # z' - z is a nearest-upsampled map: constant on every 4x4 block.
    delta = np.asarray(z2 - z).reshape(2, 4, 4, 8, 4, 4)
    np.testing.assert_allclose(delta, np.broadcast_to(delta[:, :, :1, :, :1], delta.shape),
                               atol=1e-6)


def test_model_output_shape_and_bad_input(tiny_models, tiny_forward):
    x = jnp.zeros((2, 32, 64, 3))
    assert tiny_forward[True](tiny_models[True], x).shape == (2, 32, 64, 9)
    with pytest.raises(ValueError, match="multiples of 16"):
        tiny_models[True](jnp.zeros((1, 24, 64, 3)))


def test_pool_and_upsample_against_numpy():
    x = np.random.default_rng(1).standard_normal((1, 8, 12, 2)).astype(np.float32)
    pooled = np.asarray(max_pool(jnp.asarray(x), 4))
    for i in range(2):
        for j in range(3):
            np.testing.assert_array_equal(pooled[0, i, j], x[0, 4 * i:4 * i + 4,
                                                             4 * j:4 * j + 4].max(axis=(0, 1)))
    np.testing.assert_array_equal(np.asarray(upsample(jnp.asarray(x), 2)),
                                  x.repeat(2, axis=1).repeat(2, axis=2))


def reference_conv(x: np.ndarray, kernel: np.ndarray, wrap: bool) -> np.ndarray:
    """Cross-correlation by explicit taps: columns padded circularly (or zero), rows zero."""
    half = kernel.shape[0] // 2
    padded = np.pad(x, ((0, 0), (half, half), (0, 0), (0, 0)))
    padded = np.pad(padded, ((0, 0), (0, 0), (half, half), (0, 0)),
                    mode="wrap" if wrap else "constant")
    h, w = x.shape[1:3]
    out = np.zeros((*x.shape[:3], kernel.shape[-1]))
    for i in range(kernel.shape[0]):
        for j in range(kernel.shape[1]):
            out += padded[:, i:i + h, j:j + w] @ kernel[i, j]
    return out


@pytest.mark.parametrize("wrap", [True, False])
def test_wall_conv_pads_columns_circularly_and_rows_with_zeros(wrap):
    conv = WallConv(3, 5, 3, wrap=wrap, use_bias=False, rngs=nnx.Rngs(0))
    x = np.random.default_rng(2).standard_normal((1, 6, 10, 3)).astype(np.float32)
    expected = reference_conv(x, np.asarray(conv.conv.kernel[...]), wrap)
    np.testing.assert_allclose(np.asarray(conv(jnp.asarray(x))), expected, atol=1e-4)


def test_wrap_makes_the_network_equivariant_to_circular_column_shifts(tiny_models,
                                                                      tiny_forward):
    x = jnp.asarray(np.random.default_rng(4).standard_normal((1, 32, 64, 3)), jnp.float32)
    shift = FRRN.total_stride
    for wrap, model in tiny_models.items():
        out = np.asarray(tiny_forward[wrap](model, x))
        shifted = np.asarray(tiny_forward[wrap](model, jnp.roll(x, shift, axis=2)))
        error = np.abs(np.roll(out, shift, axis=2) - shifted).max()
        if wrap:
            assert error < 1e-4 * np.abs(out).max()
        else:  # zero padding: the seam at column 0 moves with the shift, so no equivariance
            assert error > 1e-2 * np.abs(out).max()


# ---------------------------------------------------------------------- per-image statistics
def batch_norms(features: int, seed: int) -> dict[bool, WallBatchNorm]:
    """A plain and a per-image batch norm with the same non-trivial scale and shift."""
    rng = np.random.default_rng(seed)
    scale, bias = rng.uniform(0.5, 2.0, features), rng.normal(0.0, 1.0, features)
    norms = {}
    for per_image in (False, True):
        norm = WallBatchNorm(features, per_image=per_image, rngs=nnx.Rngs(0))
        norm.scale[...] = jnp.asarray(scale, jnp.float32)
        norm.bias[...] = jnp.asarray(bias, jnp.float32)
        norms[per_image] = norm
    return norms


def test_per_image_batch_norm_normalises_each_image_as_batch_norm_would_it_alone():
    x = jnp.asarray(np.random.default_rng(5).normal(2.0, 3.0, (3, 4, 6, 5)), jnp.float32)
    norms = batch_norms(5, seed=6)
    for norm in norms.values():
        norm.train()
    out = np.asarray(norms[True](x))
    alone = np.concatenate([np.asarray(batch_norms(5, seed=6)[False](x[i:i + 1]))
                            for i in range(3)])  # training mode: the image's own statistics
    np.testing.assert_allclose(out, alone, atol=1e-4)
    # Whatever the mode: inference uses the image's statistics too.
    norms[True].eval()
    np.testing.assert_allclose(np.asarray(norms[True](x)), out, atol=1e-6)
    # The running averages move as plain batch norm's do, from the whole batch.
    norms[False](x)
    for name in ("mean", "var"):
        np.testing.assert_allclose(np.asarray(getattr(norms[True], name)[...]),
                                   np.asarray(getattr(norms[False], name)[...]), rtol=1e-5)


def test_with_per_image_statistics_an_image_ignores_its_batch_and_wraps_as_before():
    model = FRRN(**TINY, per_image_statistics=True, rngs=nnx.Rngs(3))
    forward = nnx.jit(lambda m, x: m(x))
    x = jnp.asarray(np.random.default_rng(7).standard_normal((2, 32, 64, 3)), jnp.float32)
    for mode in (model.train, model.eval):
        mode()
        together = np.asarray(forward(model, x))
        np.testing.assert_allclose(together[1], np.asarray(forward(model, x[1:]))[0],
                                   atol=1e-4 * np.abs(together).max())
    shift = FRRN.total_stride
    shifted = np.asarray(forward(model, jnp.roll(x, shift, axis=2)))
    np.testing.assert_allclose(shifted, np.roll(together, shift, axis=2),
                               atol=1e-4 * np.abs(together).max())


# ---------------------------------------------------------------------- losses
def numpy_pixel_ce(logits: np.ndarray, labels: np.ndarray) -> np.ndarray:
    logits = logits.astype(np.float64)
    shifted = logits - logits.max(-1, keepdims=True)
    log_probs = shifted - np.log(np.exp(shifted).sum(-1, keepdims=True))
    safe = np.where(labels == 255, 0, labels)
    return -np.take_along_axis(log_probs, safe[..., None], axis=-1)[..., 0]


@pytest.fixture(scope="module")
def loss_case():
    rng = np.random.default_rng(5)
    logits = rng.standard_normal((3, 8, 16, 9)).astype(np.float32) * 3
    labels = rng.integers(0, 9, (3, 8, 16)).astype(np.uint8)
    labels[0, :2] = 255                     # some unannotated pixels
    labels[2] = 255
    labels[2, 0, :5] = 4                    # fewer annotated pixels than K = 13
    return logits, labels


def test_cross_entropy_ignores_unannotated_pixels(loss_case):
    logits, labels = loss_case
    ce = numpy_pixel_ce(logits, labels)[labels != 255].mean()
    assert float(cross_entropy(jnp.asarray(logits), jnp.asarray(labels))) == \
        pytest.approx(ce, rel=1e-5)


def test_bootstrapped_loss_is_the_cross_entropy_of_the_hardest_pixels(loss_case):
    logits, labels = loss_case
    ce = numpy_pixel_ce(logits, labels)
    k = math.ceil(0.10 * 8 * 16)
    chosen = []
    for image in range(3):
        values = np.sort(ce[image][labels[image] != 255])[::-1]
        chosen.append(values[:k])
    expected = np.concatenate(chosen).mean()
    got = bootstrapped_cross_entropy(jnp.asarray(logits), jnp.asarray(labels), fraction=0.10)
    assert float(got) == pytest.approx(expected, rel=1e-5)
    everything = bootstrapped_cross_entropy(jnp.asarray(logits), jnp.asarray(labels),
                                            fraction=1.0)
    assert float(everything) == pytest.approx(ce[labels != 255].mean(), rel=1e-5)


def test_bootstrapped_gradient_touches_only_the_hardest_pixels(loss_case):
    logits, labels = loss_case
    grad = jax.grad(lambda l: bootstrapped_cross_entropy(l, jnp.asarray(labels)))(
        jnp.asarray(logits))
    touched = np.abs(np.asarray(grad)).sum(-1) > 0
    assert touched[0].sum() == math.ceil(0.10 * 8 * 16)
    assert not touched[labels == 255].any()
    assert touched[2].sum() == 5
