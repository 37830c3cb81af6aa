"""Training: a tiny overfit, resume-equals-uninterrupted, checkpoints, the CLI commands."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx, serialization

from sewer_jax import io
from sewer_jax.cli import main
from sewer_jax.config import TrainConfig, load_config
from sewer_jax.errors import InputError
from sewer_jax.segment.checkpoint import load_model, save_model, shipped_checkpoint
from sewer_jax.segment.data import SegmentationDataset, load_batch
from sewer_jax.segment.frrn import FRRN
from sewer_jax.segment.loss import cross_entropy
from sewer_jax.segment import train as train_module
from sewer_jax.segment.train import (METRICS_FILE, MODEL_FILE, batches_from, checkpoint_manager,
                                     compiled_train_step, init_state, learning_rate_schedule,
                                     make_predict,
                                     model_kwargs, optimizer, recorded_start, restore_latest,
                                     save_checkpoint, start_from, train)
from sewer_jax.synth.wall.spec import CLASS_NAMES

TINY = dict(base_filters=4, residual_filters=2, frrus_per_level=1)
# One optimisation setting and batch shape for every test: the train step compiles once.
FAST = dict(learning_rate=3e-3, loss="cross_entropy", checkpoint_every=2, eval_every=0,
            log_every=1)


def planted_chunk(rng: np.random.Generator, rows: int, cols: int):
    """Grey noisy wall with a bright joint band (class 1) and a dark residue blob (class 3)."""
    image = np.clip(rng.normal(120, 8, (rows, cols, 3)), 0, 255)
    label = np.zeros((rows, cols), np.uint8)
    r0 = int(rng.integers(0, rows - rows // 4))
    image[r0:r0 + rows // 8] += 90
    label[r0:r0 + rows // 8] = 1
    c0 = int(rng.integers(0, cols - cols // 4))
    rr = int(rng.integers(rows // 2, rows - rows // 8))
    image[rr:rr + rows // 8, c0:c0 + cols // 6] -= 80
    label[rr:rr + rows // 8, c0:c0 + cols // 6] = 3
    return np.clip(image, 0, 255).astype(np.uint8), label


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("dataset")
    rng = np.random.default_rng(0)
    for split, count in (("train", 4), ("val", 2), ("test", 1)):
        for i in range(count):
            image, label = planted_chunk(rng, 64, 128)
            io.write_image(root / split / "images" / f"{i:06d}.png", image)
            io.write_image(root / split / "labels" / f"{i:06d}.png", label)
    io.atomic_write_json(root / "dataset.json", {"format": "sewer-jax/dataset@1",
                                                 "classes": list(CLASS_NAMES)})
    return root


def tiny_config(dataset: Path, **changes) -> TrainConfig:
    base = dict(dataset=str(dataset), steps=4, batch_size=2, size=(32, 64), **FAST, **TINY)
    return TrainConfig(**{**base, **changes})


def test_warmup_ramps_the_step_and_keeps_the_optimiser_state_alike():
    """Adam's steps of a constant gradient are lr long; the ramp scales step t by (t+1) / N."""
    params = {"w": jnp.zeros(3)}
    grads = {"w": jnp.array([2.0, -0.5, 1e-3])}
    states = {}
    for warmup in (0, 1, 4):
        tx = optimizer(TrainConfig(learning_rate=1e-3, warmup_steps=warmup))
        state = states[warmup] = tx.init(params)
        for t in range(6):
            updates, state = tx.update(grads, state, params)
            expected = 1e-3 * (min((t + 1) / warmup, 1.0) if warmup else 1.0)
            np.testing.assert_allclose(np.abs(updates["w"]), expected, rtol=1e-4, atol=1e-12)
    # One structure with and without the ramp: a run resumes under a changed warm-up.
    assert jax.tree.structure(states[0]) == jax.tree.structure(states[4])
    assert jax.tree.structure(states[0]) == jax.tree.structure(states[1])


def test_decay_ends_the_run_on_a_cosine_down_to_its_fraction():
    """A ramp of 3, a constant middle and a cosine over the last 4 of 10 steps, as the
    lengths of Adam's steps of a constant gradient; one state structure throughout."""
    cfg = TrainConfig(learning_rate=1e-3, warmup_steps=3, steps=10, decay_steps=4,
                      decay_to=0.2)
    tx, params = optimizer(cfg), {"w": jnp.zeros(2)}
    state = tx.init(params)
    lengths = []
    for _ in range(cfg.steps):
        updates, state = tx.update({"w": jnp.array([1.0, -3.0])}, state, params)
        lengths.append(float(np.abs(updates["w"]).mean()))
    cosine = [0.2 + 0.8 * 0.5 * (1 + np.cos(np.pi * k / 3)) for k in range(4)]
    expected = 1e-3 * np.array([1 / 3, 2 / 3, 1, 1, 1, 1, *cosine])
    np.testing.assert_allclose(lengths, expected, rtol=1e-4)
    np.testing.assert_allclose([learning_rate_schedule(cfg)(t) for t in range(10)], expected,
                               rtol=1e-6)
    plain = optimizer(TrainConfig(learning_rate=1e-3)).init(params)
    assert jax.tree.structure(state) == jax.tree.structure(plain)


def test_a_ramp_and_a_decay_longer_than_the_run_are_refused(dataset, tmp_path):
    with pytest.raises(InputError, match="do not fit in the run's 4 steps"):
        train(tiny_config(dataset, warmup_steps=3, decay_steps=2), tmp_path, progress=False)


def test_a_checkpoint_of_adam_at_a_constant_rate_resumes(tmp_path):
    """Checkpoints from before the rate was a schedule lack its step count; they resume."""
    import optax

    cfg = TrainConfig(**FAST)
    graphdef, old = init_state(FRRN(**TINY, rngs=nnx.Rngs(0)), optax.adam(cfg.learning_rate))
    seven = jnp.asarray(7, jnp.int32)
    old = old._replace(step=seven, opt_state=(old.opt_state[0]._replace(count=seven),
                                              old.opt_state[1]))
    manager = checkpoint_manager(tmp_path / "old", cfg)
    save_checkpoint(manager, old)
    manager.wait_until_finished()
    manager.close()
    _, template = init_state(FRRN(**TINY, rngs=nnx.Rngs(1)), optimizer(cfg))
    _, wider = init_state(FRRN(**{**TINY, "base_filters": 6}, rngs=nnx.Rngs(1)), optimizer(cfg))
    manager = checkpoint_manager(tmp_path / "old", cfg)
    try:
        restored = restore_latest(manager, template)
        # A checkpoint of another network is a clear error, not orbax's traceback.
        with pytest.raises(InputError, match="does not fit this training configuration"):
            restore_latest(manager, wider)
    finally:
        manager.close()
    assert int(restored.step) == 7 and int(restored.opt_state[1].count) == 7
    assert jax.tree.structure(restored) == jax.tree.structure(template)
    for x, y in zip(jax.tree.leaves(restored.params), jax.tree.leaves(old.params)):
        np.testing.assert_array_equal(x, y)


def test_tiny_model_overfits_a_planted_batch():
    rng = np.random.default_rng(1)
    pairs = [planted_chunk(rng, 32, 64) for _ in range(2)]
    images = jnp.asarray(np.stack([p[0] for p in pairs]).astype(np.float32) / 255 - 0.5)
    labels = jnp.asarray(np.stack([p[1] for p in pairs]))
    cfg = TrainConfig(**FAST, **TINY)
    model = FRRN(**TINY, rngs=nnx.Rngs(0))
    tx = optimizer(cfg)
    graphdef, state = init_state(model, tx)
    step = compiled_train_step(graphdef, cfg)
    losses = []
    for _ in range(60):
        state, loss, _ = step(state, images, labels)
        losses.append(float(loss))
    assert losses[-1] < 0.2 * losses[0]
    trained = nnx.merge(graphdef, state.params, state.batch_stats, copy=True)
    accuracy = (make_predict(trained)(images) == np.asarray(labels)).mean()
    assert accuracy > 0.95
    assert float(cross_entropy(trained(images), labels)) < losses[0]


def test_resumed_run_matches_an_uninterrupted_one(dataset, tmp_path):
    # Repeat-factor draws (with replacement, from (seed, epoch)) must resume alike too.
    cfg = tiny_config(dataset, repeat_threshold=0.5, tensorboard=True)
    straight = train(cfg, tmp_path / "straight", progress=False)
    first = train(cfg, tmp_path / "resumed", stop_after=2, progress=False)
    assert first.step == 2
    second = train(cfg, tmp_path / "resumed", progress=False)
    assert second.resumed_from == 2 and second.step == 4
    a, meta_a = load_model(straight.model_file)
    b, _ = load_model(second.model_file)
    for x, y in zip(*(jax_leaves(m) for m in (a, b))):
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7)
    records = [json.loads(line) for line in
               (tmp_path / "resumed" / METRICS_FILE).read_text().splitlines()]
    assert [r["step"] for r in records if "loss" in r] == [1, 2, 3, 4]
    assert [r["learning_rate"] for r in records if "loss" in r] == pytest.approx([3e-3] * 4)
    assert records[-1]["split"] == "val" and 0.0 <= records[-1]["miou"] <= 1.0
    # TensorBoard: the same numbers; the resumed run's file purges steps past its start
    # (TensorBoard keeps the events before a purge step: the restored step's stay).
    events = tensorboard_events(tmp_path / "resumed" / "tensorboard")
    assert [e.session_log.status for e in events if e.HasField("session_log")] == [1]
    assert [e.step for e in events if e.HasField("session_log")] == [3]
    scalars = {(e.step, v.tag): v.simple_value for e in events for v in e.summary.value}
    for r in records:
        if "loss" in r:
            assert scalars[(r["step"], "train/loss")] == pytest.approx(r["loss"], rel=1e-6)
    assert scalars[(4, "val/miou")] == pytest.approx(records[-1]["miou"], rel=1e-6)
    assert meta_a["training"]["steps"] == 4 and meta_a["input_size"] == [32, 64]
    assert meta_a["preprocessing"]["resize_from"] == [64, 128]  # the dataset's chunks
    # Every chunk holds background, joint and residue, and no other class: nothing to repeat.
    assert meta_a["training"]["repeat_factors"] == dict.fromkeys(CLASS_NAMES, 1.0)
    # A long run ended early: lowering `steps` below the newest checkpoint exports it as is.
    ended = train(tiny_config(dataset, steps=3), tmp_path / "resumed", progress=False)
    assert ended.step == 4 and ended.val is not None
    again = train(cfg, tmp_path / "resumed", progress=False)  # asked once more: nothing new
    assert again.step == 4
    records = [json.loads(line) for line in
               (tmp_path / "resumed" / METRICS_FILE).read_text().splitlines()]
    assert [(r["step"], r.get("split")) for r in records].count((4, "val")) == 1
    np.testing.assert_array_equal(jax_leaves(load_model(ended.model_file)[0])[0],
                                  jax_leaves(b)[0])
    assert meta_a["model"] == {"num_classes": 9, "in_channels": 3, "wrap": True,
                               "per_image_statistics": True, **TINY}


def test_a_run_killed_while_evaluating_evaluates_that_step_again(dataset, tmp_path, monkeypatch):
    """The val record of a step is written before its checkpoint: a run that dies in between
    resumes from the checkpoint before and evaluates the step again."""
    import sewer_jax.segment.train as train_module

    cfg = tiny_config(dataset, eval_every=2, checkpoint_every=2)
    real = train_module.evaluate_split

    def dies(*args, **kwargs):
        raise KeyboardInterrupt  # the process killed while evaluating step 2
    monkeypatch.setattr(train_module, "evaluate_split", dies)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, tmp_path / "run", progress=False)
    monkeypatch.setattr(train_module, "evaluate_split", real)
    resumed = train(cfg, tmp_path / "run", progress=False)
    lines = (tmp_path / "run" / METRICS_FILE).read_text().splitlines()
    records = [json.loads(line) for line in lines]
    assert resumed.step == 4
    assert [r["step"] for r in records if r.get("split") == "val"] == [2, 4]


def tensorboard_events(log_dir: Path) -> list:
    """Every event in ``log_dir``'s event files, oldest file first (TFRecord framing:
    length, its CRC, the serialised Event, its CRC)."""
    import struct

    from tensorboardX.proto.event_pb2 import Event

    events = []
    for path in sorted(log_dir.glob("events.out.tfevents.*")):
        raw, at = path.read_bytes(), 0
        while at < len(raw):
            (length,) = struct.unpack_from("<Q", raw, at)
            events.append(Event.FromString(raw[at + 12:at + 12 + length]))
            at += 12 + length + 4
    return events


def test_tensorboard_without_tensorboardx_is_a_clear_error(tmp_path, monkeypatch):
    import sys

    from sewer_jax.segment.train import TensorBoardLog

    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # as if not installed
    with pytest.raises(InputError, match=r"sewer-jax\[tensorboard\]") as err:
        TensorBoardLog(tmp_path / "tb", 0)
    assert err.value.key == "train.tensorboard"


def test_a_run_can_start_from_a_trained_model(dataset, tmp_path):
    first = train(tiny_config(dataset), tmp_path / "first", progress=False)
    start, _ = load_model(first.model_file)
    # Two steps at a negligible rate: the weights are the start's, not a fresh draw.
    cfg = tiny_config(dataset, steps=2, learning_rate=1e-12, seed=5,
                      init_from=str(first.model_file))
    train(cfg, tmp_path / "tuned", stop_after=1, progress=False)
    # The resumed run takes its weights from its checkpoint and its origin from its record.
    moved = first.model_file.rename(first.model_file.with_name("moved.frrn"))
    tuned = train(cfg, tmp_path / "tuned", progress=False)
    assert tuned.resumed_from == 1
    model, meta = load_model(tuned.model_file)
    params = [np.asarray(p) for p in jax.tree.leaves(nnx.state(model, nnx.Param))]
    expected = [np.asarray(p) for p in jax.tree.leaves(nnx.state(start, nnx.Param))]
    for x, y in zip(params, expected):
        np.testing.assert_allclose(x, y, atol=1e-8)
    fresh = train(tiny_config(dataset, steps=1, learning_rate=1e-12, seed=5),
                  tmp_path / "fresh", progress=False)
    drawn, _ = load_model(fresh.model_file)
    assert not np.allclose(jax_leaves(drawn)[0], jax_leaves(start)[0])
    origin = meta["training"]["init_from"]
    assert origin["path"] == str(first.model_file) and origin["training"]["steps"] == 4
    with pytest.raises(InputError, match="train.init_from") as err:
        train(tiny_config(dataset, init_from=str(moved), base_filters=6),
              tmp_path / "mismatch", progress=False)
    assert "base_filters" in str(err.value)


def test_a_run_trains_on_several_dataset_folders(dataset, tmp_path, monkeypatch):
    second = shutil.copytree(dataset, tmp_path / "second")
    for split in ("train", "val"):  # one chunk fewer in each of the copy's splits
        for kind in ("images", "labels"):
            (second / split / kind / "000001.png").unlink()
    trained_on = []

    def counting_batches(train_set, *args, **kwargs):
        trained_on.append(len(train_set))
        return batches_from(train_set, *args, **kwargs)

    monkeypatch.setattr(train_module, "batches_from", counting_batches)
    folders = (str(dataset), str(second))
    cfg = dataclasses.replace(tiny_config(dataset, steps=2), dataset=folders)
    result = train(cfg, tmp_path / "run", progress=False)
    assert trained_on == [4 + 3] and result.val["images"] == 2 + 1
    _, meta = load_model(result.model_file)
    assert meta["training"]["dataset"] == list(folders)
    config = tmp_path / "train.yaml"
    config.write_text(f"train:\n  dataset: [{dataset}, {second}]\n")
    assert load_config(config).train.datasets == folders


def test_a_broken_start_record_is_named(tmp_path):
    assert recorded_start(tmp_path) is None  # a run from before the record: no origin
    (tmp_path / "start.json").write_text("{not json")
    with pytest.raises(InputError, match="start.json: init_from: not a training run's start"):
        recorded_start(tmp_path)


def jax_leaves(model):
    return [np.asarray(leaf) for leaf in jax.tree.leaves(nnx.state(model))]


def test_saved_model_round_trips_with_its_batch_statistics(tmp_path):
    model = FRRN(**TINY, rngs=nnx.Rngs(2))
    x = jnp.asarray(np.random.default_rng(3).standard_normal((2, 32, 64, 3)), jnp.float32)
    model.train()
    model(x)  # moves the batch-norm running averages away from their initial values
    model.eval()
    path = save_model(tmp_path / "m.frrn", model, {"model": TINY, "note": "x"})
    loaded, meta = load_model(path)
    assert meta["note"] == "x"
    np.testing.assert_array_equal(np.asarray(loaded(x)), np.asarray(model(x)))


def test_bad_checkpoints_are_input_errors(tmp_path):
    junk = tmp_path / "junk.frrn"
    junk.write_bytes(b"not msgpack at all")
    with pytest.raises(InputError, match="junk.frrn"):
        load_model(junk)
    model = FRRN(**TINY, rngs=nnx.Rngs(0))
    wrong = save_model(tmp_path / "wrong.frrn", model, {"model": {**TINY, "base_filters": 8}})
    with pytest.raises(InputError, match="do not fit"):
        load_model(wrong)
    with pytest.raises(InputError, match="not found|missing"):
        load_model(tmp_path / "absent.frrn")
    payload = serialization.msgpack_restore(wrong.read_bytes())
    state = jax.tree.map(np.asarray, payload["state"])
    for name, edit, message in (
            ("nometa", lambda p: p.pop("meta"), "meta: expected the metadata"),
            ("notjson", lambda p: p.update(meta="{model: 1"), "meta: expected the metadata"),
            ("list", lambda p: p.update(meta="[1]"), "meta: expected the metadata"),
            ("half", lambda p: p.update(meta=json.dumps({"model": TINY}), state=jax.tree.map(
                lambda x: x.astype(np.float16) if x.dtype == np.float32 else x, state)), "dtypes"),
            ("nan", lambda p: p.update(meta=json.dumps({"model": TINY}), state=jax.tree.map(
                lambda x: np.full_like(x, np.nan) if x.dtype == np.float32 else x, state)),
             "not finite")):
        broken = dict(payload)
        edit(broken)
        (tmp_path / f"{name}.frrn").write_bytes(serialization.msgpack_serialize(broken))
        with pytest.raises(InputError, match=f"{name}.frrn: .*{message}"):
            load_model(tmp_path / f"{name}.frrn")


def test_shipped_checkpoint_loads_and_names_its_budget():
    model, meta = load_model(shipped_checkpoint())
    assert shipped_checkpoint().stat().st_size < 30e6
    assert meta["classes"] == list(CLASS_NAMES)
    assert meta["training"]["steps"] > 0 and "val" in meta
    assert isinstance(model, FRRN)
    # Shipped calibrated: its class priors were fitted on val splits, and say so.
    from sewer_jax.segment.infer import recorded_offsets

    assert recorded_offsets(meta, shipped_checkpoint())[0] == 0.0
    assert meta["calibration"]["split"] == "val"
    cfg = TrainConfig(init_from="shipped")  # the defaults' architecture is the shipped one
    fresh = FRRN(**model_kwargs(cfg), rngs=nnx.Rngs(1))
    origin = start_from(fresh, cfg)
    assert origin["path"] == str(shipped_checkpoint()) and origin["training"]["steps"] > 0
    np.testing.assert_array_equal(jax_leaves(fresh)[0], jax_leaves(model)[0])
    # Without wrap padding (the ablation's other arm), or with the other batch-norm
    # statistics: the same weights, no mismatch.
    other = dataclasses.replace(cfg, wrap=False,
                                per_image_statistics=not model.per_image_statistics)
    plain = FRRN(**model_kwargs(other), rngs=nnx.Rngs(1))
    assert start_from(plain, other) is not None and not plain.wrap
    assert plain.per_image_statistics == other.per_image_statistics
    for x, y in zip(jax_leaves(plain), jax_leaves(model)):
        np.testing.assert_array_equal(x, y)


def test_cli_model_info_prints_the_layer_table(capsys):
    assert main(["model-info"]) == 0
    out = capsys.readouterr().out
    assert "levels/6/2/second/conv" in out and "parameters" in out
    assert main(["model-info", "--set", "train.base_filters=8"]) == 0
    assert capsys.readouterr().out != out


def test_cli_train_reports_a_missing_dataset(tmp_path, capsys):
    config = tmp_path / "train.yaml"
    config.write_text(f"train:\n  dataset: {tmp_path / 'nowhere'}\n  out: {tmp_path / 'run'}\n")
    assert main(["train", str(config)]) == 2
    assert "dataset folder not found" in capsys.readouterr().err
    assert MODEL_FILE not in [p.name for p in tmp_path.rglob("*")]
    assert main(["train", str(config), "--set", "train.size=[250, 500]"]) == 2  # not /16
    assert "train.size" in capsys.readouterr().err


def test_a_network_input_that_would_stretch_the_chunks_is_refused(dataset, tmp_path, capsys):
    """Inference keeps a mosaic's pixels square; training on stretched chunks would teach the
    network another scale along the pipe. The dataset's chunks are 64 x 128."""
    config = tmp_path / "train.yaml"
    config.write_text(f"train:\n  dataset: {dataset}\n  out: {tmp_path / 'run'}\n")
    for stretched in ("[256, 256]", "[128, 512]"):
        assert main(["train", str(config), "--set", f"train.size={stretched}"]) == 2
        err = capsys.readouterr().err
        assert "train.size" in err and "000000.png" in err and "a 64 x 128 chunk" in err
    assert not (tmp_path / "run" / MODEL_FILE).exists()
    with pytest.raises(InputError, match="stretched by"):  # a chunk read later is checked too
        load_batch(SegmentationDataset(dataset, "train"), [0], [0], (64, 64))
