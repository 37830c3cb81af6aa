"""Segmentation speed: the FRRN training step in Flax NNX against the same network in PyTorch.

Section ``conv``: the bottleneck alone — one full-resolution 3x3 convolution's forward, input
gradient and weight gradient (XLA's kernels vs YNNPACK; PyTorch for scale).

Section ``train``: one optimiser step (forward, bootstrapped cross-entropy, backward, Adam) at
256x512 on random data, for each batch size, in JAX (jitted :func:`make_train_step`, with and
without the YNNPACK kernels, each in its own process because XLA reads its flags once) and in
PyTorch (an equivalent FRRN: same layers, widths, wrap padding and loss), both on this CPU.
Section ``infer``: segmentation inference throughput (benchmarks/segment_infer.py).

    python benchmarks/segment.py [--sections train conv infer] [--batch 1 2] [--repeat N] [--json FILE]

PyTorch is only needed here: ``pip install -e .[bench]``.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
from common import in_fresh_process, timed, write_results

SIZE = (256, 512)


# ---------------------------------------------------------------------- JAX
def jax_train_step_ms(batch: int, repeat: int) -> dict:
    """Median ms of one jitted FRRN training step (and the compile time) in this process."""
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from sewer_jax.config import TrainConfig
    from sewer_jax.segment.frrn import FRRN, parameter_count
    from sewer_jax.segment.train import (init_state, loss_function, make_train_step,
                                         model_kwargs, optimizer)

    cfg = TrainConfig(batch_size=batch, per_image_statistics=False)  # the PyTorch twin's BN
    model = FRRN(**model_kwargs(cfg), rngs=nnx.Rngs(0))
    tx = optimizer(cfg)
    graphdef, state = init_state(model, tx)
    step = make_train_step(graphdef, tx, loss_function(cfg))
    rng = np.random.default_rng(0)
    images = jnp.asarray(rng.standard_normal((batch, *SIZE, 3), np.float32))
    labels = jnp.asarray(rng.integers(0, 9, (batch, *SIZE), np.uint8))
    start = time.perf_counter()
    jax.block_until_ready(step(state, images, labels))
    compile_s = time.perf_counter() - start
    ms = timed(lambda: jax.block_until_ready(step(state, images, labels)), repeat)
    return {"ms": ms, "compile_s": compile_s, "params": parameter_count(model),
            "xla_flags": os.environ.get("XLA_FLAGS", "")}


def jax_conv_ms(repeat: int) -> dict:
    """One wrap-padded 3x3 convolution 40 -> 24 channels at 256x512: forward, input gradient
    and weight gradient alone (ms), the FRRN's most common full-resolution shape."""
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from sewer_jax.segment.frrn import WallConv

    conv = WallConv(40, 24, 3, wrap=True, use_bias=False, rngs=nnx.Rngs(0))
    graphdef, kernel = nnx.split(conv)
    x = jnp.asarray(np.random.default_rng(0).standard_normal((1, *SIZE, 40), np.float32))

    def energy(kernel, x):
        return jnp.sum(nnx.merge(graphdef, kernel, copy=True)(x) ** 2)

    forward = jax.jit(lambda k, x: nnx.merge(graphdef, k, copy=True)(x))
    grad_x = jax.jit(jax.grad(energy, argnums=1))
    grad_w = jax.jit(jax.grad(energy, argnums=0))
    return {name: timed(lambda f=f: jax.block_until_ready(f(kernel, x)), repeat)
            for name, f in (("forward", forward), ("grad_input", grad_x),
                            ("grad_weight", grad_w))}


def jax_in_subprocess(function: str, args: tuple, fast: bool) -> dict:
    """``function(*args)`` of this file in a fresh process (XLA reads its flags once)."""
    return in_fresh_process("segment", function, args, fast_cpu_kernels=fast)


# ---------------------------------------------------------------------- PyTorch
def torch_frrn(num_classes=9, base=24, residual=16, frrus=3):
    """The same FRRN in PyTorch (layout: sewer_jax.segment.frrn's docstring)."""
    import torch
    import torch.nn.functional as F
    from torch import nn

    from sewer_jax.segment.frrn import DECODER_LEVELS, ENCODER_LEVELS

    class WallConv(nn.Module):
        def __init__(self, cin, cout, k, bias):
            super().__init__()
            self.half = k // 2
            self.conv = nn.Conv2d(cin, cout, k, padding=(self.half, 0), bias=bias)

        def forward(self, x):
            if self.half:
                x = F.pad(x, (self.half, self.half, 0, 0), mode="circular")
            return self.conv(x)

    def cbr(cin, cout, k=3):
        return nn.Sequential(WallConv(cin, cout, k, False), nn.BatchNorm2d(cout, momentum=0.1),
                             nn.ReLU())

    class RU(nn.Module):
        def __init__(self, cin, cout):
            super().__init__()
            self.body = nn.Sequential(cbr(cin, cout), WallConv(cout, cout, 3, False),
                                      nn.BatchNorm2d(cout))
            self.proj = WallConv(cin, cout, 1, False) if cin != cout else nn.Identity()

        def forward(self, x):
            return self.proj(x) + self.body(x)

    class FRRU(nn.Module):
        def __init__(self, cin, cout, factor):
            super().__init__()
            self.factor = factor
            self.body = nn.Sequential(cbr(cin + residual, cout), cbr(cout, cout))
            self.to_z = WallConv(cout, residual, 1, True)

        def forward(self, y, z):
            zp = F.max_pool2d(z, self.factor) if self.factor > 1 else z
            h = self.body(torch.cat([y, zp], 1))
            return h, z + F.interpolate(self.to_z(h), scale_factor=self.factor, mode="nearest")

    class FRRN(nn.Module):
        def __init__(self):
            super().__init__()
            self.stem = nn.Sequential(cbr(3, base, 5), *[RU(base, base) for _ in range(3)])
            self.to_z = WallConv(base, residual, 1, True)
            self.factors, levels, ch = [], [], base
            for multiple, factor in ENCODER_LEVELS + DECODER_LEVELS:
                units = []
                for _ in range(frrus):
                    units.append(FRRU(ch, multiple * base, factor))
                    ch = multiple * base
                levels.append(nn.ModuleList(units))
                self.factors.append(factor)
            self.levels = nn.ModuleList(levels)
            self.head = nn.Sequential(RU(ch + residual, base), RU(base, base), RU(base, base),
                                      WallConv(base, num_classes, 1, True))

        def forward(self, x):
            y = self.stem(x)
            z = self.to_z(y)
            factor = 1
            for level_factor, units in zip(self.factors, self.levels):
                y = F.max_pool2d(y, level_factor // factor) if level_factor > factor else \
                    F.interpolate(y, scale_factor=factor // level_factor, mode="nearest")
                factor = level_factor
                for unit in units:
                    y, z = unit(y, z)
            y = F.interpolate(y, scale_factor=factor, mode="nearest")
            return self.head(torch.cat([y, z], 1))

    return FRRN()


def torch_train_step_ms(batch: int, repeat: int) -> dict:
    import torch
    import torch.nn.functional as F

    torch.manual_seed(0)
    model = torch_frrn()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    images = torch.randn(batch, 3, *SIZE)
    labels = torch.randint(0, 9, (batch, *SIZE))
    k = int(np.ceil(0.10 * SIZE[0] * SIZE[1]))

    def step():
        opt.zero_grad(set_to_none=True)
        loss = F.cross_entropy(model(images), labels, reduction="none", ignore_index=255)
        loss = loss.flatten(1).topk(k, dim=1).values.mean()
        loss.backward()
        opt.step()

    params = sum(p.numel() for p in model.parameters())
    return {"ms": timed(step, repeat), "params": params, "threads": torch.get_num_threads(),
            "torch": torch.__version__}


# ---------------------------------------------------------------------- sections
def bench_train(args) -> dict:
    rows = []
    for batch in args.batch:
        jax_fast = jax_in_subprocess("jax_train_step_ms", (batch, args.repeat), fast=True)
        jax_plain = jax_in_subprocess("jax_train_step_ms", (batch, args.repeat), fast=False)
        torch_row = torch_train_step_ms(batch, args.repeat)
        rows.append({"batch": batch, "jax_ynn_ms": jax_fast["ms"],
                     "jax_xla_ms": jax_plain["ms"], "torch_ms": torch_row["ms"],
                     "jax_compile_s": jax_fast["compile_s"], "jax_params": jax_fast["params"],
                     "torch_params": torch_row["params"], "torch": torch_row["torch"],
                     "torch_threads": torch_row["threads"]})
    print(f"FRRN training step, {SIZE[0]}x{SIZE[1]}, ms per step (median of {args.repeat})")
    print(f"{'batch':>5s} {'JAX+YNN':>10s} {'JAX XLA':>10s} {'PyTorch':>10s} "
          f"{'per image (JAX+YNN)':>20s}")
    for r in rows:
        print(f"{r['batch']:5d} {r['jax_ynn_ms']:10.0f} {r['jax_xla_ms']:10.0f} "
              f"{r['torch_ms']:10.0f} {r['jax_ynn_ms'] / r['batch']:20.0f}")
    print(f"parameters: JAX {rows[0]['jax_params']:,}, PyTorch {rows[0]['torch_params']:,}")
    return {"size": list(SIZE), "repeat": args.repeat, "rows": rows}


def torch_conv_ms(repeat: int) -> dict:
    import torch
    import torch.nn.functional as F

    conv = torch.nn.Conv2d(40, 24, 3, padding=(1, 0), bias=False)
    x = torch.randn(1, 40, *SIZE, requires_grad=True)

    def forward_backward():
        (conv(F.pad(x, (1, 1, 0, 0), mode="circular")) ** 2).sum().backward()

    with torch.no_grad():
        forward = timed(lambda: conv(F.pad(x, (1, 1, 0, 0), mode="circular")), repeat)
    return {"forward": forward, "forward_backward": timed(forward_backward, repeat)}


def bench_conv(args) -> dict:
    """The step's bottleneck in isolation: one full-resolution convolution and its gradients."""
    fast = jax_in_subprocess("jax_conv_ms", (args.repeat,), fast=True)
    plain = jax_in_subprocess("jax_conv_ms", (args.repeat,), fast=False)
    torch_row = torch_conv_ms(args.repeat)
    print(f"3x3 conv 40 -> 24 at {SIZE[0]}x{SIZE[1]} (wrap), ms (median of {args.repeat})")
    print(f"{'':14s} {'forward':>9s} {'grad input':>11s} {'grad weight':>12s}")
    for label, row in (("JAX XLA", plain), ("JAX YNN", fast)):
        print(f"{label:14s} {row['forward']:9.1f} {row['grad_input']:11.1f} "
              f"{row['grad_weight']:12.1f}")
    print(f"{'PyTorch':14s} {torch_row['forward']:9.1f}   forward + both gradients "
          f"{torch_row['forward_backward']:.1f}")
    return {"jax_xla": plain, "jax_ynn": fast, "torch": torch_row}


# The inference section (metres of DN300 pipe per second) lives in segment_infer.py.
from segment_infer import bench_infer  # noqa: E402

SECTIONS = {"train": bench_train, "conv": bench_conv, "infer": bench_infer}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sections", nargs="+", choices=sorted(SECTIONS), default=["train"])
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args(argv)
    if {"train", "conv"} & set(args.sections):  # their PyTorch side: fail now, not at the end
        import importlib.util

        if importlib.util.find_spec("torch") is None:
            parser.error("the train and conv sections compare with PyTorch: "
                         "pip install torch==2.13.0 (a benchmark-only extra)")
    results = {name: SECTIONS[name](args) for name in args.sections}
    write_results(args.json, results)
    return results


if __name__ == "__main__":
    main()
