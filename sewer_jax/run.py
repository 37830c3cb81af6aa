"""The whole pipeline on one inspection: poses → mosaic → labels → observations and report.

Each stage reads what the one before wrote into the run folder and writes its own outputs
atomically (SPEC §4). ``run.json`` in the folder records which stages finished, how long each
took and what they ran on (the inspection and the configuration). Running again on the same
folder reuses every finished stage and continues with the first unfinished one, so an
interrupted run (a crash, Ctrl-C, a lost session) resumes where it stopped; a different
input redoes the stages that read it and every stage after them: the inspection
(``inspection.json``, the frame files' sizes and times), the pose source or poses file and the
``tracking`` settings for the poses; ``unroll`` and ``stitch`` for the mosaic; the model file
and ``segment`` for the labels; ``report`` for the report. Files are told by their bytes (or,
for frames, size and time), not their names; the inspection folder's path counts too (the
mosaic and the report record it), so a moved copy is run again. Each stage also records its
outputs' bytes: one that another command has since rewritten (``sewer-jax unroll`` into the
same folder) or that was deleted is made again, with every stage after it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from os import PathLike
from pathlib import Path
from typing import Callable

from sewer_jax import __version__, io
from sewer_jax.config import Config, config_to_dict
from sewer_jax.errors import InputError
from sewer_jax.io._common import read_bytes, read_json_object
from sewer_jax.io.atomic import folder_lock, remove_interrupted_writes
from sewer_jax.pipeline import ESTIMATE_RECORDS, read_given_poses, resolve_poses, run_unroll

RUN_JSON = "run.json"
POSE_SOURCES = ("estimated", "axis")  # the sources that are not a file
ProgressFactory = Callable[[str, str], Callable[[int, int], None]]


@dataclasses.dataclass(frozen=True)
class RunResult:
    """Where the run's outputs are and what each stage cost."""

    out_dir: Path
    report_html: Path
    seconds: dict[str, float]   # per stage, this run or the one that finished it
    reused: tuple[str, ...]     # stages finished by an earlier run


def _content(path: Path, what: str) -> dict:
    """A file named by its place and its bytes: the same path may hold another file later."""
    digest = hashlib.sha256(read_bytes(path, what=what)).hexdigest()
    return {"file": str(path.resolve()), "sha256": digest}


def _file_stamp(path: Path, known: dict | None = None) -> dict:
    """A file's size, modification time and sha256; the hash is taken from ``known`` (an
    earlier stamp) while size and time are unchanged, so an untouched output is not read."""
    stat = path.stat()
    stamp = {"size": stat.st_size, "mtime_ns": stat.st_mtime_ns}
    if isinstance(known, dict) and all(known.get(k) == v for k, v in stamp.items()) \
            and isinstance(known.get("sha256"), str):
        return {**stamp, "sha256": known["sha256"]}
    return {**stamp, "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


def _outputs_stamp(out: Path, names: list[str] | None, known: dict | None = None
                   ) -> dict[str, dict] | None:
    """The stamps of a stage's outputs ``names`` (in ``out``); None where one is missing or the
    stage cannot name them (an index that does not read)."""
    if names is None or not all((out / name).is_file() for name in names):
        return None
    known = known if isinstance(known, dict) else {}
    return {name: _file_stamp(out / name, known.get(name)) for name in names}


def _same_outputs(recorded: dict, now: dict) -> bool:
    """Whether the outputs hold the bytes they held when recorded (their times may differ)."""
    return set(recorded) == set(now) and all(
        isinstance(recorded[name], dict) and recorded[name].get("sha256") == now[name]["sha256"]
        for name in now)


def _frames_stamp(frames: io.FrameSource) -> str:
    """The frame files' names, sizes and modification times, hashed: reading every frame's
    bytes would cost as much as a stage, and a copied-over or re-rendered frame changes its
    time."""
    digest = hashlib.sha256()
    for path in frames.files():
        stat = path.stat()
        digest.update(f"{path.name}\0{stat.st_size}\0{stat.st_mtime_ns}\n".encode())
    return digest.hexdigest()


def _inputs(inspection: io.Inspection, config: Config, poses: str,
            checkpoint: str | PathLike | None) -> dict:
    """Everything a stage's outputs may depend on, by name (see ``STAGE_INPUTS``)."""
    from sewer_jax.segment.checkpoint import shipped_checkpoint

    model = Path(checkpoint) if checkpoint is not None else shipped_checkpoint()
    sections = config_to_dict(config)
    return {"inspection": {"folder": str(inspection.root.resolve()),
                           "inspection_json": _content(inspection.json_path,
                                                       "inspection")["sha256"],
                           "frames": _frames_stamp(inspection.frames)},
            "poses": (str(poses) if str(poses) in POSE_SOURCES
                      else _content(Path(poses), "poses file")),
            "checkpoint": _content(model, "model file"),
            # poses read from a file owe nothing to the tracking settings
            "config.tracking": sections["tracking"] if str(poses) == "estimated" else None,
            **{f"config.{name}": sections[name] for name in ("unroll", "stitch", "segment",
                                                             "report")}}


# What each stage reads besides the outputs of the stages before it (whose own inputs it
# therefore shares): changing a report threshold redoes the report, not the poses.
STAGE_INPUTS = {"poses": ("inspection", "poses", "config.tracking"),
                "mosaic": ("config.unroll", "config.stitch"),
                "labels": ("checkpoint", "config.segment"),
                "report": ("config.report",)}


def _stage_inputs(inputs: dict) -> dict[str, dict]:
    """Each stage's inputs with those of the stages before it."""
    cumulative, names = {}, []
    for stage, own in STAGE_INPUTS.items():
        names += own
        cumulative[stage] = {name: inputs[name] for name in names}
    return cumulative


def _load_stages(path: Path) -> dict:
    """The finished stages recorded in ``run.json`` (none for a missing or damaged one)."""
    if not path.is_file():
        return {}
    try:
        stages = read_json_object(path).get("stages")
    except InputError:  # a damaged record only costs a fresh run
        return {}
    return stages if isinstance(stages, dict) else {}


def run_inspection(inspection: io.Inspection, out_dir: str | PathLike, config: Config, *,
                   poses: str = "estimated", checkpoint: str | PathLike | None = None,
                   progress: ProgressFactory | None = None,
                   log: Callable[[str], None] = lambda _: None) -> RunResult:
    """Run (or resume) every stage on ``inspection`` into ``out_dir``.

    ``poses``: ``"estimated"`` (default), ``"axis"`` or a poses.csv; ``checkpoint``: the FRRN
    model (default: the shipped one); ``progress(stage, unit)`` makes a progress callback for
    a stage; ``log`` receives one line per stage.
    """
    if str(poses) not in ("estimated", "axis"):  # a bad file fails before a record is dropped
        read_given_poses(inspection, poses)
    out = Path(out_dir)
    io.make_folder(out)
    with folder_lock(out):  # one run at a time: a second would remove the first's writes
        return _run_stages(inspection, out, config, poses, checkpoint, progress, log)


def _run_stages(inspection: io.Inspection, out: Path, config: Config, poses: str,
                checkpoint: str | PathLike | None, progress: ProgressFactory | None,
                log: Callable[[str], None]) -> RunResult:
    from sewer_jax.report.run import report_run
    from sewer_jax.segment.cleanup import OpeningCleanup
    from sewer_jax.segment.infer import OUTPUT_STEMS, segment_run

    state_file = out / RUN_JSON
    needs = _stage_inputs(_inputs(inspection, config, poses, checkpoint))
    done = _load_stages(state_file)
    reporter = progress or (lambda stage, unit: None)
    remove_interrupted_writes(out)

    def save_state():
        io.atomic_write_json(state_file, {"stages": done, "sewer_jax_version": __version__})

    def estimate():
        resolved, _ = resolve_poses(inspection, poses, config, out,
                                    progress=reporter("match", "pairs"))
        io.write_poses_csv(out / "poses.csv", resolved)

    def mosaic():
        resolved = io.read_poses_csv(out / "poses.csv", expected_count=inspection.frame_count)
        # poses.csv is the poses stage's output: rewriting it would change its recorded bytes.
        run_unroll(inspection, resolved, out, config, poses_source=str(poses),
                   progress=reporter("unroll", "frames"), write_poses=False)

    def labels():
        cfg = config.segment
        segment_run(out, checkpoint, tile_rows=cfg.chunk_rows, overlap_rows=cfg.overlap_rows,
                    batch=cfg.tiles_per_batch, overlay_alpha=cfg.overlay_alpha,
                    cleanup=OpeningCleanup.from_config(cfg), progress=reporter("segment", "tiles"))

    def report():
        report_run(out, inspection_dir=inspection.root, config=config)

    def files(*names: str) -> Callable[[], list[str]]:
        return lambda: list(names)

    def mosaics(*stems: str) -> Callable[[], list[str] | None]:
        def names():
            found = [io.mosaic_files(out, stem) for stem in stems]
            return None if None in found else [p.name for paths in found for p in paths]
        return names

    estimated = ESTIMATE_RECORDS if str(poses) == "estimated" else ()
    # Each stage, in order, with its main output and all the files it writes: a user may
    # have deleted one to have it made again, or another command rewritten it.
    stages = {"poses": ("poses.csv", files("poses.csv", *estimated), estimate),
              "mosaic": ("mosaic.json", mosaics("mosaic"), mosaic),
              "labels": ("labels.json", mosaics(*OUTPUT_STEMS), labels),
              "report": ("report.html", files("report.html", "observations.csv",
                                              "observations.json"), report)}
    seconds, reused = {}, []
    for stage, (output, outputs, step) in stages.items():
        record = done.get(stage)
        reusable = (isinstance(record, dict) and record.get("inputs") == needs[stage]
                    and isinstance(record.get("seconds"), (int, float)))
        if reusable:
            recorded = record.get("outputs")
            now = _outputs_stamp(out, outputs(), recorded)
            # A record from before outputs were stamped takes its files as they are.
            reusable = now is not None and (
                recorded is None or (isinstance(recorded, dict) and _same_outputs(recorded, now)))
            if reusable and now != recorded:  # stamped now, or the same bytes at new times
                record["outputs"] = now
                save_state()
        if reusable:
            seconds[stage] = float(record["seconds"])
            reused.append(stage)
            made_by = record.get("sewer_jax_version")
            other = f", by sewer-jax {made_by}" if made_by and made_by != __version__ else ""
            log(f"{stage}: reused ({seconds[stage]:.1f} s in an earlier run{other})")
            continue
        # Everything after a stage that runs again depends on it: forget those, on disk too
        # before the stage overwrites anything, so a run cut short in it never leaves a record
        # of outputs that are no longer there.
        for later in list(stages)[list(stages).index(stage):]:
            done.pop(later, None)
        save_state()
        started = time.perf_counter()
        step()
        seconds[stage] = time.perf_counter() - started
        done[stage] = {"seconds": seconds[stage], "output": output, "inputs": needs[stage],
                       "outputs": _outputs_stamp(out, outputs()),
                       "sewer_jax_version": __version__}
        save_state()
        log(f"{stage}: {seconds[stage]:.1f} s")
    return RunResult(out_dir=out, report_html=out / "report.html", seconds=seconds,
                     reused=tuple(reused))
