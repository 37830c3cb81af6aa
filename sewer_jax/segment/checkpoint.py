"""A trained FRRN as one file: weights, batch-norm statistics and the metadata to use them.

The file (``*.frrn``) is a msgpack map ``{"format", "meta", "state"}`` (flax's msgpack codec,
which stores arrays exactly): ``meta`` is JSON text — the model's constructor arguments
(``meta["model"]``), the SPEC §5 class names, the input size, the preprocessing settings and
the training budget — and ``state`` the model's variables as nested dicts of arrays. It is
written atomically. Resumable training checkpoints (with the optimiser state) are orbax's, in
the run folder (:mod:`sewer_jax.segment.train`); this file is what a trained run exports and
what :func:`shipped_checkpoint` bundles inside the package.
"""

from __future__ import annotations

import json
from os import PathLike
from pathlib import Path

import jax
import numpy as np
from flax import nnx, serialization

from sewer_jax.errors import InputError
from sewer_jax.io import atomic_write_bytes
from sewer_jax.io._common import read_bytes
from sewer_jax.segment.frrn import FRRN

FORMAT = "sewer-jax/frrn@1"
SHIPPED_NAME = "frrn-synthetic.frrn"


def save_model(path: str | PathLike, model: FRRN, meta: dict) -> Path:
    """Write ``model``'s variables and ``meta`` (must hold ``meta["model"]``) to ``path``."""
    if "model" not in meta:
        raise ValueError("meta must record the model's constructor arguments under 'model'")
    state = jax.tree.map(np.asarray, nnx.to_pure_dict(nnx.state(model)))
    payload = {"format": FORMAT, "meta": json.dumps(meta), "state": state}
    return atomic_write_bytes(path, serialization.msgpack_serialize(payload))


def _layout(tree):
    """Every array's shape and dtype, in the tree's structure."""
    return jax.tree.map(lambda x: (tuple(x.shape), str(x.dtype)), tree)


def load_model(path: str | PathLike) -> tuple[FRRN, dict]:
    """The model saved at ``path`` (in eval mode) and its metadata."""
    path = Path(path)
    raw = read_bytes(path, what="model checkpoint")
    try:
        payload = serialization.msgpack_restore(raw)
    except Exception as err:  # noqa: BLE001 - msgpack raises many kinds on a corrupt file
        raise InputError(f"not a readable model checkpoint ({type(err).__name__})",
                         file=path) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise InputError(f"expected format {FORMAT!r}, got {found!r}", file=path, key="format")
    try:
        meta = json.loads(payload["meta"])
    except (KeyError, TypeError, ValueError):
        meta = None
    if not isinstance(meta, dict):
        raise InputError("expected the metadata as JSON text of an object", file=path,
                         key="meta")
    kwargs = meta.get("model")
    if not isinstance(kwargs, dict):
        raise InputError("the checkpoint does not record the model's arguments", file=path,
                         key="meta.model")
    try:
        model = FRRN(**kwargs, rngs=nnx.Rngs(0))  # eager: fast (host initialisers)
        state = nnx.state(model)
        weights = jax.tree.map(np.asarray, payload["state"])
        if _layout(weights) != _layout(nnx.to_pure_dict(state)):
            raise ValueError("the stored arrays' names, shapes or dtypes differ")
        if not all(np.isfinite(x).all() for x in jax.tree.leaves(weights)):
            raise ValueError("some stored values are not finite")
        nnx.replace_by_pure_dict(state, weights)
        nnx.update(model, state)
    except (TypeError, ValueError, KeyError) as err:
        raise InputError(f"weights do not fit an FRRN with {kwargs}: {err}", file=path,
                         key="state") from None
    model.eval()
    return model, meta


def shipped_checkpoint() -> Path:
    """The model trained on the synthetic dataset that ships inside the package."""
    path = Path(__file__).parent / "models" / SHIPPED_NAME
    if not path.is_file():
        raise InputError("the package's bundled segmentation model is missing (reinstall "
                         "sewer-jax, or pass a checkpoint trained with `sewer-jax train`)",
                         file=path)
    return path
