"""Training the FRRN on a SPEC §7 dataset: Adam, bootstrapped cross-entropy, resumable.

**The step.** The model is split once into a graph definition and its state (``nnx.split``:
parameters and batch-norm statistics); :func:`make_train_step` jits one pure function of
``(TrainState, images, labels)`` that merges them, runs the network in training mode (batch
statistics, running averages updated), takes the loss gradient and applies one optax Adam
update. Everything the run needs to continue — parameters, batch-norm statistics, Adam moments
and the step count — is in :class:`TrainState`, a plain pytree.

**Data order.** Step ``s`` trains on batch ``s mod n`` of epoch ``s div n`` (``n`` batches per
epoch, the last partial batch dropped), and each epoch's order and flips come from
``(seed, epoch)`` alone (:func:`sewer_jax.segment.data.epoch_plan`). A run resumed from the
checkpoint at step ``s`` therefore sees exactly the batches the uninterrupted run would have
seen, and ends with the same parameters. With ``train.repeat_threshold`` the epoch draws its
chunks with repeat-factor weights instead (:func:`sewer_jax.segment.data.repeat_factors`:
chunks holding a class rarer than the threshold come more often), computed from the train
split's label maps when the run starts, so a resumed run draws the same batches too.

**Checkpoints.** Orbax writes ``OUT/checkpoints/<step>/`` every ``checkpoint_every`` steps and
at the end (orbax finalises a step by renaming its folder, so an interrupted save is never
taken for a finished one); ``train`` restores the newest one when it starts. At the end the
trained model is exported with :func:`sewer_jax.segment.checkpoint.save_model` to
``OUT/model.frrn`` (parameters and batch statistics only, with the metadata inference needs).

**Fine-tuning.** ``train.init_from`` starts from an exported model's weights and batch
statistics (``shipped`` = the bundled one) instead of random ones, with fresh Adam moments and
the step count at 0: a longer run on more walls, or on a user's own labelled pipes. The
architecture must match the config's. The run records where it started in ``OUT/start.json``
when it begins, and the exported model carries that record (its ``training.init_from``, with
that model's own budget). A resumed run takes its weights from its checkpoint and its origin
from ``start.json``: ``init_from`` is not read again, so the start file may be gone or replaced.

**Logs.** ``OUT/metrics.jsonl`` has one record per ``log_every`` steps and at the last step
(loss, mIoU of the training batches since the last record, seconds per step; after a resume
the first record covers the steps since the checkpoint) and one per evaluation on the val
split (mIoU, per-class IoU); it is rewritten atomically, and records past the restored step
are dropped on resume. With ``train.tensorboard`` the same records also go to TensorBoard event
files in ``OUT/tensorboard/`` (:class:`TensorBoardLog`, needs the ``tensorboard`` extra).

**Speed on CPU.** XLA:CPU's own convolution weight gradient is slow (≈ 14x its forward);
routing dots and convolutions through YNNPACK (:func:`sewer_jax.segment.use_fast_cpu_kernels`,
called by the CLI before JAX starts) makes the step ≈ 2x faster here (benchmarks/segment.py).
The same command runs unchanged on a GPU.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import sys
import time
from os import PathLike
from pathlib import Path
from typing import Any, Callable, Iterator, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from sewer_jax.config import TrainConfig
from sewer_jax.errors import InputError
from sewer_jax.io import atomic_write_text
from sewer_jax.segment import data as seg_data
from sewer_jax.segment import metrics as seg_metrics
from sewer_jax.segment.frrn import FRRN, WEIGHTLESS_OPTIONS
from sewer_jax.segment.loss import bootstrapped_cross_entropy, cross_entropy

MODEL_FILE = "model.frrn"
METRICS_FILE = "metrics.jsonl"
CHECKPOINT_DIR = "checkpoints"
START_FILE = "start.json"
TENSORBOARD_DIR = "tensorboard"


class TrainState(NamedTuple):
    """Everything a training run carries from one step to the next (a pytree)."""

    params: Any        # nnx.State of the nnx.Param variables
    batch_stats: Any   # nnx.State of everything else (batch-norm running averages)
    opt_state: Any     # optax state
    step: jax.Array    # int32 scalar: steps taken


def model_kwargs(cfg: TrainConfig) -> dict:
    """The FRRN constructor arguments a config asks for (recorded in every checkpoint)."""
    return {"num_classes": seg_metrics.NUM_CLASSES, "in_channels": 3, "wrap": cfg.wrap,
            "base_filters": cfg.base_filters, "residual_filters": cfg.residual_filters,
            "frrus_per_level": cfg.frrus_per_level,
            "per_image_statistics": cfg.per_image_statistics}


def loss_function(cfg: TrainConfig) -> Callable[[jax.Array, jax.Array], jax.Array]:
    if cfg.loss == "bootstrapped":
        return lambda logits, labels: bootstrapped_cross_entropy(
            logits, labels, fraction=cfg.bootstrap_fraction)
    return cross_entropy


def learning_rate_schedule(cfg: TrainConfig) -> optax.Schedule:
    """The learning rate of each step (the optimiser's count, from 0): a linear ramp over
    ``warmup_steps``, ``learning_rate``, then a cosine over the last ``decay_steps`` to
    ``decay_to`` of it at step ``steps - 1``."""
    rate = cfg.learning_rate
    pieces, boundaries = [], []
    if cfg.warmup_steps > 1:  # step t (from 0) at (t + 1) / N of the rate: none is wasted
        pieces.append(optax.linear_schedule(rate / cfg.warmup_steps, rate,
                                            cfg.warmup_steps - 1))
        boundaries.append(cfg.warmup_steps)
    pieces.append(optax.constant_schedule(rate))
    if cfg.decay_steps > 0:
        boundaries.append(cfg.steps - cfg.decay_steps)
        pieces.append(optax.cosine_decay_schedule(rate, cfg.decay_steps - 1, cfg.decay_to)
                      if cfg.decay_steps > 1 else optax.constant_schedule(rate * cfg.decay_to))
    return pieces[0] if len(pieces) == 1 else optax.join_schedules(pieces, boundaries)


def optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """Adam on ``cfg``'s learning-rate schedule (:func:`learning_rate_schedule`).

    Always a schedule (a constant one without warm-up or decay), so the optimiser state has
    one structure whatever the schedule is and a run resumes under a changed one."""
    return optax.adam(learning_rate_schedule(cfg))


def init_state(model: FRRN, tx: optax.GradientTransformation) -> tuple[nnx.GraphDef, TrainState]:
    """Split ``model`` (in training mode) into its graph definition and a fresh TrainState."""
    model.train()
    graphdef, params, batch_stats = nnx.split(model, nnx.Param, ...)
    return graphdef, TrainState(params, batch_stats, tx.init(params), jnp.zeros((), jnp.int32))


def make_train_step(graphdef: nnx.GraphDef, tx: optax.GradientTransformation,
                    loss_fn: Callable[[jax.Array, jax.Array], jax.Array]):
    """Jitted ``(state, images f32 [B,H,W,3], labels u8 [B,H,W]) -> (state, loss, pred u8)``."""

    def loss_and_updates(params, batch_stats, images, labels):
        # copy=True: fresh Variables inside this trace (reused ones belong to the caller's).
        model = nnx.merge(graphdef, params, batch_stats, copy=True)
        logits = model(images)
        _, _, new_stats = nnx.split(model, nnx.Param, ...)
        return loss_fn(logits, labels), (new_stats, logits)

    @jax.jit
    def train_step(state: TrainState, images: jax.Array, labels: jax.Array):
        (loss, (batch_stats, logits)), grads = jax.value_and_grad(
            loss_and_updates, has_aux=True)(state.params, state.batch_stats, images, labels)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        pred = jnp.argmax(logits, axis=-1).astype(jnp.uint8)
        return TrainState(params, batch_stats, opt_state, state.step + 1), loss, pred

    return train_step


def compiled_train_step(graphdef: nnx.GraphDef, cfg: TrainConfig):
    """:func:`make_train_step` for ``cfg``, one per model structure and optimisation setting
    in a process, so chunks of a run and repeated runs reuse the compiled step."""
    schedule = {"learning_rate": cfg.learning_rate, "warmup_steps": cfg.warmup_steps}
    if cfg.decay_steps:  # the run's length only matters to a decay
        schedule.update(steps=cfg.steps, decay_steps=cfg.decay_steps, decay_to=cfg.decay_to)
    return _cached_train_step(graphdef, tuple(sorted(schedule.items())), cfg.loss,
                              cfg.bootstrap_fraction)


@functools.lru_cache(maxsize=8)
def _cached_train_step(graphdef: nnx.GraphDef, schedule: tuple, loss: str,
                       bootstrap_fraction: float):
    cfg = TrainConfig(**dict(schedule), loss=loss, bootstrap_fraction=bootstrap_fraction)
    return make_train_step(graphdef, optimizer(cfg), loss_function(cfg))


@functools.lru_cache(maxsize=8)
def _cached_predict(graphdef: nnx.GraphDef):
    @jax.jit
    def predict(variables, images):
        logits = nnx.merge(graphdef, variables, copy=True)(images)
        return jnp.argmax(logits, axis=-1).astype(jnp.uint8)

    return predict


def make_predict(model: FRRN):
    """Jitted ``images f32 [B,H,W,3] -> class u8 [B,H,W]`` with the model in eval mode."""
    model.eval()
    graphdef, variables = nnx.split(model)
    predict = _cached_predict(graphdef)
    return lambda images: np.asarray(predict(variables, images))


def mean_iou(confusion: np.ndarray) -> float:
    """Mean IoU over the classes present in truth or prediction (nan if none)."""
    iou = seg_metrics.iou_from_confusion(confusion)
    return float(np.nanmean(iou)) if np.isfinite(iou).any() else float("nan")


def evaluate_split(model: FRRN, dataset, cfg: TrainConfig) -> dict:
    """Confusion-matrix scores of ``model`` on ``dataset`` (every image, no augmentation)."""
    predict = make_predict(model)
    confusion = np.zeros((seg_metrics.NUM_CLASSES,) * 2, np.int64)
    for images, labels in seg_data.batches(dataset, cfg.batch_size, size=cfg.size,
                                           augment=False, seed=cfg.seed, epoch=0):
        confusion += seg_metrics.confusion_matrix(predict(images), labels)
    iou = seg_metrics.iou_from_confusion(confusion)
    return {"miou": mean_iou(confusion),
            "iou": [seg_metrics.finite_or_none(v) for v in iou],
            "images": len(dataset)}


# ---------------------------------------------------------------------- the data order
def sampling_weights(dataset, cfg: TrainConfig) -> tuple[np.ndarray | None, dict | None]:
    """Per-chunk draw weights and per-class repeat factors (None, None: a plain shuffle)."""
    if cfg.repeat_threshold == 0:
        return None, None
    per_chunk, per_class = seg_data.repeat_factors(seg_data.class_presence(dataset),
                                                   cfg.repeat_threshold)
    return per_chunk, {name: round(float(f), 3)
                       for name, f in zip(seg_metrics.CLASS_NAMES, per_class)}


def batches_from(dataset, cfg: TrainConfig, first_step: int, steps: int,
                 weights: np.ndarray | None = None) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """The training batches of steps ``first_step .. steps-1`` (see the module docstring);
    ``weights``: the chunks' draw weights (:func:`sampling_weights`), None for a shuffle."""
    per_epoch = len(dataset) // cfg.batch_size
    if per_epoch == 0:
        raise InputError(f"the train split has {len(dataset)} images, fewer than one batch "
                         f"of {cfg.batch_size}", file=", ".join(cfg.datasets),
                         key="train.batch_size")

    def produce():
        step = first_step
        while step < steps:
            epoch, offset = divmod(step, per_epoch)
            plan = seg_data.epoch_plan(len(dataset), cfg.batch_size, augment=True,
                                       seed=cfg.seed, epoch=epoch, shuffle=True,
                                       drop_last=True, weights=weights)
            for indices, flips in plan[offset:per_epoch][:steps - step]:
                images, labels = seg_data.load_batch(dataset, indices, flips, cfg.size)
                yield np.asarray(seg_data.preprocess(images)), labels
                step += 1

    return seg_data.prefetched(produce, depth=2)


# ---------------------------------------------------------------------- checkpoints & logs
def checkpoint_manager(run_dir: Path, cfg: TrainConfig):
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(max_to_keep=cfg.keep_checkpoints, create=True)
    # The handler named up front lets a fresh manager read a checkpoint's metadata.
    return ocp.CheckpointManager((run_dir / CHECKPOINT_DIR).absolute(), options=options,
                                 item_handlers=ocp.StandardCheckpointHandler())


def _array_signature(tree) -> list[tuple[tuple[int, ...], str]]:
    """The shapes and dtypes of a tree's arrays, sorted: orbax's metadata tree keeps the
    arrays but not the containers (named tuples come back as dicts), so only these compare."""
    return sorted((tuple(leaf.shape), str(leaf.dtype)) for leaf in jax.tree.leaves(tree))


def restore_latest(manager, template: TrainState) -> TrainState | None:
    """The newest checkpoint restored into ``template``'s structure, or None if there is none.

    A checkpoint from before the learning rate was always a schedule (Adam with a constant
    rate: no step count beside Adam's) is restored in that structure and given the count.
    One that fits neither is a clear error naming the checkpoint. The structure is chosen
    from the checkpoint's metadata before anything is read: a failed orbax restore leaves
    its reads pending (unawaited coroutines that warn when the event loop is gone)."""
    import orbax.checkpoint as ocp

    step = manager.latest_step()
    if step is None:
        return None
    adam, schedule = template.opt_state
    legacy = template._replace(opt_state=(adam, optax.EmptyState()))
    stored = _array_signature(manager.item_metadata(step))
    structure = next((s for s in (template, legacy) if _array_signature(s) == stored), None)
    if structure is None:
        raise InputError(f"the checkpoint at step {step} does not fit this training "
                         f"configuration (its {len(stored)} arrays differ in number or shape "
                         f"from the {len(_array_signature(template))} this network and "
                         f"optimiser need); start a new run folder (train.out) or fine-tune "
                         f"from its model.frrn (train.init_from)", file=manager.directory)
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, structure)
    restored = manager.restore(step, args=ocp.args.StandardRestore(abstract))
    if structure is template:
        return restored
    count = restored.opt_state[0].count
    return restored._replace(opt_state=(restored.opt_state[0], schedule._replace(count=count)))


def save_checkpoint(manager, state: TrainState) -> None:
    import orbax.checkpoint as ocp

    manager.save(int(state.step), args=ocp.args.StandardSave(state), force=True)


class MetricsLog:
    """``metrics.jsonl``: records in memory, the whole file rewritten atomically on flush;
    ``mirror`` (a :class:`TensorBoardLog`) gets every new record too."""

    def __init__(self, path: Path, resume_step: int, mirror: TensorBoardLog | None = None):
        self.path = path
        self.mirror = mirror
        self.records: list[dict] = []
        if path.is_file() and resume_step > 0:
            for line in path.read_text(encoding="utf-8").splitlines():
                record = json.loads(line)
                if record.get("step", 0) <= resume_step:
                    self.records.append(record)

    def add(self, record: dict) -> None:
        """Append ``record``; one of the same step and split (a finished run's evaluation,
        asked again) is replaced, not repeated."""
        same = (record.get("step"), record.get("split"))
        self.records = [r for r in self.records if (r.get("step"), r.get("split")) != same]
        self.records.append(record)
        if self.mirror is not None:
            self.mirror.add(record)

    def flush(self) -> None:
        atomic_write_text(self.path, "".join(json.dumps(r) + "\n" for r in self.records))
        if self.mirror is not None:
            self.mirror.flush()


class TensorBoardLog:
    """The metrics.jsonl records as TensorBoard scalars in ``OUT/tensorboard/`` (tensorboardX).

    Training records give ``train/loss``, ``train/miou``, ``train/seconds_per_step``; val
    records ``val/miou`` and ``val/iou/<class>``. A resumed run starts a new event file that
    purges what the interrupted one logged past the restored step (TensorBoard's
    ``purge_step``, which keeps the events before it: the restored step + 1), as metrics.jsonl
    drops those records.
    """

    def __init__(self, log_dir: Path, resume_step: int):
        try:
            from tensorboardX import SummaryWriter
        except ImportError:
            raise InputError("TensorBoard logs need tensorboardX: pip install "
                             "'sewer-jax[tensorboard]'", key="train.tensorboard") from None
        # The suffix keeps a resume within the same second from overwriting the last file.
        self.writer = SummaryWriter(str(log_dir), purge_step=resume_step + 1 if resume_step
                                    else None,
                                    filename_suffix=f".from-step-{resume_step:09d}")

    def add(self, record: dict) -> None:
        step = int(record["step"])
        if record.get("split") == "val":
            scalars = {"val/miou": record["miou"]}
            scalars.update({f"val/iou/{name}": value for name, value in
                            zip(seg_metrics.CLASS_NAMES, record["iou"]) if value is not None})
        else:
            scalars = {"train/loss": record["loss"], "train/miou": record["train_miou"],
                       "train/seconds_per_step": record["seconds_per_step"],
                       "train/learning_rate": record.get("learning_rate")}
        for tag, value in scalars.items():
            if value is not None and math.isfinite(value):
                self.writer.add_scalar(tag, value, step)

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


class Progress:
    """One status line on stderr: step, loss, mIoU, seconds per step, time left."""

    def __init__(self, total: int, enabled: bool):
        self.total = total
        self.enabled = enabled
        self.interactive = sys.stderr.isatty()

    def show(self, step: int, loss: float, miou: float, seconds_per_step: float) -> None:
        if not self.enabled:
            return
        left = (self.total - step) * seconds_per_step
        line = (f"  train: step {step}/{self.total} loss {loss:.4f} mIoU {miou:.3f} "
                f"{seconds_per_step:.2f} s/step, {left / 60:.1f} min left")
        print(("\r" if self.interactive else "") + line, end="" if self.interactive else "\n",
              file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.enabled and self.interactive:
            print(file=sys.stderr)


# ---------------------------------------------------------------------- the run
@dataclasses.dataclass
class TrainResult:
    run_dir: Path
    model_file: Path
    step: int
    resumed_from: int
    seconds: float
    val: dict | None


def train(cfg: TrainConfig, run_dir: str | PathLike, *, stop_after: int | None = None,
          progress: bool = True, config_text: str | None = None) -> TrainResult:
    """Train (or continue training) into ``run_dir`` until ``cfg.steps``.

    A run folder whose newest checkpoint is already at or past ``cfg.steps`` is evaluated
    and exported as it stands: lowering ``steps`` ends a long run early.

    ``stop_after`` ends this call after that many steps (with a checkpoint) — a run split
    into chunks, or the interruption of the resume test. ``config_text`` is written to
    ``run_dir/config.yaml`` for the record.
    """
    from sewer_jax.segment.checkpoint import save_model

    started = time.perf_counter()
    run_dir = Path(run_dir)
    if not cfg.datasets:
        raise InputError("no dataset given (train.dataset)", key="train.dataset")
    if cfg.warmup_steps + cfg.decay_steps > cfg.steps:
        raise InputError(f"the ramp ({cfg.warmup_steps} steps) and the decay "
                         f"({cfg.decay_steps}) do not fit in the run's {cfg.steps} steps",
                         key="train.decay_steps")
    if any(n % FRRN.total_stride for n in cfg.size):
        raise InputError(f"network input {list(cfg.size)} must be multiples of "
                         f"{FRRN.total_stride} (the FRRN's total stride)", key="train.size")
    train_set = seg_data.open_split(cfg.datasets, "train")
    val_set = seg_data.open_split(cfg.datasets, "val")  # checked before training
    for split in (train_set, val_set):  # every chunk is checked as it is read; the first now
        seg_data.check_chunk_shape(split[0][0].shape, cfg.size, file=split.image_path(0),
                                   key="train.size")
    run_dir.mkdir(parents=True, exist_ok=True)
    if config_text is not None:
        atomic_write_text(run_dir / "config.yaml", config_text)

    model = FRRN(**model_kwargs(cfg), rngs=nnx.Rngs(cfg.seed))
    manager = checkpoint_manager(run_dir, cfg)
    if manager.latest_step() is None:
        start_meta = start_from(model, cfg)
        atomic_write_text(run_dir / START_FILE, json.dumps({"init_from": start_meta}, indent=1))
    else:
        start_meta = recorded_start(run_dir)
    tx = optimizer(cfg)
    graphdef, state = init_state(model, tx)
    restored = restore_latest(manager, state)
    state = restored if restored is not None else state
    first = int(state.step)
    last = cfg.steps if stop_after is None else min(cfg.steps, first + stop_after)

    mirror = TensorBoardLog(run_dir / TENSORBOARD_DIR, first) if cfg.tensorboard else None
    log = MetricsLog(run_dir / METRICS_FILE, first, mirror)
    bar = Progress(cfg.steps, progress)
    weights, factors = sampling_weights(train_set, cfg)
    train_step = compiled_train_step(graphdef, cfg)
    rate = learning_rate_schedule(cfg)
    confusion = np.zeros((seg_metrics.NUM_CLASSES,) * 2, np.int64)
    losses: list[float] = []
    window_start = time.perf_counter()
    val = None

    def evaluate_and_log(state: TrainState, step: int) -> dict:
        result = evaluate_split(nnx.merge(graphdef, state.params, state.batch_stats, copy=True),
                                val_set, cfg)
        log.add({"step": step, "split": "val", **result})
        log.flush()
        return result

    for images, labels in batches_from(train_set, cfg, first, last, weights):
        state, loss, pred = train_step(state, images, labels)
        losses.append(float(loss))
        confusion += seg_metrics.confusion_matrix(np.asarray(pred), labels)
        step = int(state.step)
        if step % cfg.log_every == 0 or step == cfg.steps:
            seconds = (time.perf_counter() - window_start) / len(losses)
            record = {"step": step, "loss": float(np.mean(losses)),
                      "train_miou": mean_iou(confusion), "seconds_per_step": seconds,
                      "learning_rate": float(rate(step - 1))}
            log.add(record)
            log.flush()
            bar.show(step, record["loss"], record["train_miou"], seconds)
            confusion[:] = 0
            losses.clear()
            window_start = time.perf_counter()
        # Evaluated before the checkpoint: a run killed between them evaluates that step
        # again on resume, where the other order would lose its val record for good.
        if step == cfg.steps or (cfg.eval_every and step % cfg.eval_every == 0):
            val = evaluate_and_log(state, step)
        if step % cfg.checkpoint_every == 0 or step == last:
            save_checkpoint(manager, state)
    if first >= cfg.steps:  # already there (or past it: `steps` lowered to end a long run)
        val = evaluate_and_log(state, first)
    bar.close()
    if mirror is not None:
        mirror.close()
    manager.wait_until_finished()
    manager.close()

    model = nnx.merge(graphdef, state.params, state.batch_stats, copy=True)
    step = int(state.step)
    model_file = run_dir / MODEL_FILE
    chunk_shape = train_set[0][0].shape[:2]
    save_model(model_file, model,
               training_meta(cfg, step, val, start_meta, factors, chunk_shape))
    return TrainResult(run_dir, model_file, step, first, time.perf_counter() - started, val)


def start_from(model: FRRN, cfg: TrainConfig) -> dict | None:
    """Load ``cfg.init_from``'s weights into ``model``; returns that model's metadata.

    The architecture must match the config's, except for the options that hold no weights
    (``wrap``, the padding; ``per_image_statistics``, the batch norms' statistics), so the
    wrap ablation can fine-tune one start both ways and a model trained with the batches'
    statistics can go on with each image's.

    The weights are only the start: a run folder with checkpoints restores them over it.
    """
    if not cfg.init_from:
        return None
    from sewer_jax.segment.checkpoint import load_model, shipped_checkpoint

    path = shipped_checkpoint() if cfg.init_from == "shipped" else Path(cfg.init_from)
    start, meta = load_model(path)
    wanted = model_kwargs(cfg)
    differ = sorted(k for k in set(meta["model"]) | set(wanted)
                    if k not in WEIGHTLESS_OPTIONS and meta["model"].get(k) != wanted.get(k))
    if differ:
        raise InputError(f"{path} is an FRRN with {meta['model']}, the config asks for "
                         f"{wanted} (differing: {', '.join(differ)})",
                         key="train.init_from")
    nnx.update(model, nnx.state(start))
    return {"path": str(path), "training": meta.get("training"), "val": meta.get("val")}


def recorded_start(run_dir: Path) -> dict | None:
    """The origin a run recorded when it began (``start.json``; None for a fresh start).

    A run folder from before the record existed has no origin to report."""
    path = run_dir / START_FILE
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())["init_from"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise InputError(f"not a training run's start record ({err}); a run folder "
                         "resumes with the start.json it began with", file=path,
                         key="init_from") from None


def training_meta(cfg: TrainConfig, step: int, val: dict | None,
                  start: dict | None = None, repeat_factors: dict | None = None,
                  chunk_shape: Sequence[int] = seg_data.CHUNK_SIZE) -> dict:
    """What a checkpoint records beside the weights (SPEC §5 classes, input, budget).

    ``start`` is the model a fine-tuning run began from (its own budget, nested), so the
    whole training history stays with the weights; ``repeat_factors``, the per-class factors
    of repeat-factor sampling, if the run used it; ``chunk_shape``, the (rows, cols) of
    the chunks the network input was resized from.
    """
    return {"model": model_kwargs(cfg), "classes": list(seg_metrics.CLASS_NAMES),
            "input_size": list(cfg.size),
            "preprocessing": {"colour": "ycbcr", "window": seg_data.DEFAULT_WINDOW,
                              "min_std": seg_data.DEFAULT_MIN_STD,
                              "resize_from": [int(n) for n in chunk_shape]},
            "training": {"steps": step, "batch_size": cfg.batch_size,
                         "learning_rate": cfg.learning_rate,
                         "warmup_steps": cfg.warmup_steps, "decay_steps": cfg.decay_steps,
                         "decay_to": cfg.decay_to, "loss": cfg.loss,
                         "bootstrap_fraction": cfg.bootstrap_fraction, "seed": cfg.seed,
                         "dataset": cfg.dataset if isinstance(cfg.dataset, str)
                         else list(cfg.datasets), "backend": jax.default_backend(),
                         "repeat_threshold": cfg.repeat_threshold,
                         "repeat_factors": repeat_factors, "init_from": start},
            "val": val}
