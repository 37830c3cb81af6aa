"""The ``sewer-jax`` command line: a thin layer over :mod:`sewer_jax.pipeline`.

Every user-fixable problem (bad inspection folder, poses file, config) is printed as one line
``sewer-jax: error: <file>: <key>: <message>`` with exit code 2 — never a traceback.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path
from typing import Sequence

from sewer_jax import __version__

EXIT_INPUT_ERROR = 2
#: where compiled programs are kept between runs: a folder, or "off"
COMPILATION_CACHE_ENV = "SEWER_JAX_COMPILATION_CACHE"
_CACHE_MIN_COMPILE_S = 0.5  # programs that compile faster than this are not worth a file


def compilation_cache_dir(environ=None) -> Path | None:
    """The folder for XLA's compiled programs: ``$SEWER_JAX_COMPILATION_CACHE`` (``off`` or
    empty: none), by default ``$XDG_CACHE_HOME/sewer-jax/xla`` (``~/.cache/sewer-jax/xla``)."""
    environ = os.environ if environ is None else environ
    chosen = environ.get(COMPILATION_CACHE_ENV)
    if chosen is not None:
        return None if chosen.strip().lower() in ("", "off") else Path(chosen).expanduser()
    base = environ.get("XDG_CACHE_HOME") or Path("~/.cache").expanduser()
    return Path(base) / "sewer-jax" / "xla"


def _enable_compilation_cache() -> None:
    """Keep compiled programs between runs: every command compiles its programs (the
    tracking, the stitching, the FRRN) for the inspection's sizes, which took 20 of a 40-frame
    unroll's 49 s; a later run of the same sizes loads them. A folder that cannot be made
    (a read-only home) leaves the cache off: it only saves time."""
    folder = compilation_cache_dir()
    if folder is None:
        return
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return
    if not os.access(folder, os.W_OK):
        return
    settings = {"jax_compilation_cache_dir": str(folder),
                "jax_persistent_cache_min_compile_time_secs": _CACHE_MIN_COMPILE_S}
    if "jax" not in sys.modules:  # JAX reads them when imported: `config` and the like never do
        for key, value in settings.items():
            os.environ.setdefault(key.upper(), str(value))
        return
    import jax

    for key, value in settings.items():
        jax.config.update(key, value)


def _progress(label: str, unit: str = "frames"):
    """A one-line progress counter on stderr (redrawn in place on a terminal)."""
    started = time.perf_counter()
    interactive = sys.stderr.isatty()

    def report(done: int, total: int) -> None:
        if interactive or done == total:
            rate = done / max(time.perf_counter() - started, 1e-9)
            end = "\n" if done == total else ""
            print(f"\r  {label}: {done}/{total} {unit} ({rate:.1f}/s)", end=end, file=sys.stderr,
                  flush=True)
    return report


def _int_at_least(minimum: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {value}")
        return value
    return parse


def _add_config_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", type=Path,
                        help="YAML configuration (see configs/default.yaml for every key)")
    parser.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[],
                        dest="overrides", help="override one config value (repeatable)")


def _config(args):
    from sewer_jax.config import load_config
    return load_config(args.config, args.overrides)


def _with_stitch_flags(config, args):
    """``--no-lighting`` / ``--no-seam`` / ``--no-poisson`` switch stitching steps off."""
    import dataclasses

    off = {step: False for step in ("lighting", "seam", "poisson")
           if getattr(args, f"no_{step}", False)}
    return dataclasses.replace(config, stitch=dataclasses.replace(config.stitch, **off)) \
        if off else config


UNSEEN_NOTE_BELOW = 0.99  # unroll: a mosaic seen less than this gets a note on why


def cmd_unroll(args) -> int:
    from sewer_jax import io
    from sewer_jax.pipeline import resolve_poses, run_unroll

    config = _with_stitch_flags(_config(args), args)
    inspection = io.load_inspection(args.inspection)
    io.make_folder(args.out)
    poses, source = resolve_poses(inspection, args.poses, config, args.out,
                                  progress=_progress("match", unit="pairs"))
    result = run_unroll(inspection, poses, args.out, config, poses_source=source,
                        progress=_progress("unroll"))
    print(f"wrote {result.poses_csv}")
    for path in result.mosaic_files:
        print(f"wrote {path}")
    print(f"mosaic {result.rows} x {result.cols} px from {inspection.frame_count} frames "
          f"({source} poses) in {result.seconds:.1f} s")
    _print_bridged_note(args.out)
    if result.seen_fraction < UNSEEN_NOTE_BELOW:
        print(f"note: {100 * (1 - result.seen_fraction):.1f} % of the mosaic is unseen (black): "
              "no frame's band showed it. If the sensor crops the image circle, the crown and "
              "invert near the camera are missing; a larger unroll.lookahead_m (the bands "
              f"began {result.lookahead_m:.3g} m ahead) puts them where more of the ring is "
              "seen.")
    return 0


def cmd_run(args) -> int:
    from sewer_jax import io
    from sewer_jax.run import run_inspection

    config = _with_stitch_flags(_config(args), args)
    inspection = io.load_inspection(args.inspection)
    started = time.perf_counter()
    result = run_inspection(inspection, args.out, config, poses=args.poses,
                            checkpoint=args.checkpoint, progress=_progress,
                            log=lambda line: print(f"  {line}", file=sys.stderr, flush=True))
    stages = ", ".join(f"{stage} {seconds:.1f} s" for stage, seconds in result.seconds.items())
    reused = f" (reused: {', '.join(result.reused)})" if result.reused else ""
    print(f"report: {result.report_html}")
    print(f"{inspection.frame_count} frames in {time.perf_counter() - started:.1f} s: "
          f"{stages}{reused}")
    _print_bridged_note(args.out)
    return 0


def _print_bridged_note(run_dir) -> None:
    from sewer_jax.pipeline import bridged_note

    note = bridged_note(run_dir)
    if note is not None:
        print(f"note: {note}; see tracking.json")


def cmd_demo(args) -> int:
    from sewer_jax.demo import run_demo

    config = _config(args)
    started = time.perf_counter()
    result = run_demo(args.out, config, frames=args.frames, size=args.size, seed=args.seed,
                      progress=_progress,
                      log=lambda line: print(f"  {line}", file=sys.stderr, flush=True))
    poses = result.pose_summary
    print(f"camera path against the truth: lateral {poses['lateral_mm_median']:.2f} mm, "
          f"rotation {poses['rotation_deg_median']:.3f} deg (medians), axial at most "
          f"{poses['axial_percent_of_distance_max']:.2f} % of {poses['distance_m']:.2f} m")
    counts = ", ".join(f"{name} {n}" for name, n in sorted(result.class_counts.items()))
    print(f"observations: {sum(result.class_counts.values())} ({counts or 'none'})")
    stages = ", ".join(f"{stage} {seconds:.1f} s" for stage, seconds in result.run.seconds.items())
    print(f"demo in {time.perf_counter() - started:.1f} s: render {result.rendered_s:.1f} s, "
          f"{stages}")
    print(f"inspection: {result.inspection}")
    print(f"report:     {result.run.report_html}")
    return 0


def _value_error_as_input(fn):
    """Spec validation raises ValueError; on the command line it is a bad argument."""
    from sewer_jax.errors import InputError

    try:
        return fn()
    except ValueError as err:
        raise InputError(str(err), key="arguments") from None


def cmd_synth(args) -> int:
    from sewer_jax.synth.inspection import SynthSpec, write_synthetic_inspection

    _config(args)
    spec = SynthSpec(frames=args.frames, seed=args.seed, preset=args.preset,
                     diameter_mm=args.diameter_mm, material=args.material,
                     jpeg_quality=args.jpeg_quality, size_px=args.size,
                     spacing_mm=args.spacing_mm)
    spec = _value_error_as_input(spec.resolved)
    started = time.perf_counter()
    out = write_synthetic_inspection(args.out, spec, progress=_progress("render"))
    print(f"wrote {out} ({spec.frames} frames, preset {spec.preset}, DN{spec.diameter_mm:g} "
          f"{spec.material}, JPEG q{spec.jpeg_quality}) in {time.perf_counter() - started:.1f} s")
    return 0


def cmd_synth_dataset(args) -> int:
    from sewer_jax.synth.dataset import DatasetSpec, write_dataset

    _config(args)
    spec = DatasetSpec(walls=args.walls, seed=args.seed, length_m=args.length_m,
                       diameter_mm=args.diameter_mm)
    _value_error_as_input(spec.validate)
    out = write_dataset(args.out, spec, progress=_progress("walls", unit="walls"))
    print(f"wrote {out} ({spec.walls} walls)")
    return 0


def cmd_evaluate_poses(args) -> int:
    import json

    from sewer_jax import io
    from sewer_jax.errors import InputError
    from sewer_jax.tracking.evaluate import local_axis_truth, pose_errors

    _config(args)
    truth = io.read_poses_csv(args.truth)
    if len(truth) < 2:  # before the estimate is read: its count would be blamed
        raise InputError("need at least two frames to compare paths", file=args.truth)
    estimate = io.read_poses_csv(args.estimate, expected_count=len(truth))
    sections_file = args.truth.parent / "sections.json"
    # A synthetic truth: its pipe sections may be displaced. Read before anything is printed.
    sections = io.read_truth_sections(sections_file) if sections_file.is_file() else None
    summary = pose_errors(estimate, truth).summary()
    print(f"{summary['frames']} frames over {summary['distance_m']:.2f} m (gauge-aligned)")
    print(f"{'':10s} {'median':>10s} {'max':>10s}")
    for label, key, unit in (("lateral", "lateral_mm", "mm"), ("axial", "axial_mm", "mm"),
                             ("rotation", "rotation_deg", "deg")):
        print(f"{label:10s} {summary[key + '_median']:10.3f} {summary[key + '_max']:10.3f} {unit}")
    print(f"axial error at most {summary['axial_percent_of_distance_max']:.3f} % of the distance")
    if sections is not None:
        local = pose_errors(estimate, local_axis_truth(truth, sections)).summary()
        print(f"relative to the local pipe axis ({sections_file.name}): lateral median "
              f"{local['lateral_mm_median']:.3f} mm, max {local['lateral_mm_max']:.3f} mm")
        summary["local_axis"] = local
    if args.json:
        print(json.dumps(summary))
    return 0


def cmd_report(args) -> int:
    from sewer_jax.report.run import report_run

    config = _config(args)
    result = report_run(args.run_dir, inspection_dir=args.inspection, config=config)
    counts: dict[str, int] = {}
    for obs in result.observations:
        counts[obs.class_name] = counts.get(obs.class_name, 0) + 1
    for path in (result.observations_csv, result.observations_json, result.report_html):
        print(f"wrote {path}")
    per_class = ", ".join(f"{name} {n}" for name, n in counts.items()) or "none"
    print(f"{len(result.observations)} observations ({per_class}) in {result.seconds:.1f} s")
    if result.unsure:
        print(f"{len(result.unsure)} more defects not listed, their confidence below "
              f"report.min_confidence ({config.report.min_confidence:g}): "
              + ", ".join(f"{o.class_name} at {o.z_start_m:.2f} m" for o in result.unsure))
    return 0


def cmd_segment(args) -> int:
    from sewer_jax.segment.cleanup import OpeningCleanup
    from sewer_jax.segment.infer import segment_run

    cfg = _config(args).segment
    result = segment_run(args.run_dir, args.checkpoint, tile_rows=cfg.chunk_rows,
                         overlap_rows=cfg.overlap_rows, batch=cfg.tiles_per_batch,
                         overlay_alpha=cfg.overlay_alpha, cleanup=OpeningCleanup.from_config(cfg),
                         progress=_progress("segment", "tiles"))
    for path in result.files:
        print(f"wrote {path}")
    print(f"labels {result.grid.rows} x {result.grid.cols} px in {result.seconds:.1f} s "
          f"({result.checkpoint.name}); mean confidence {result.mean_confidence:.3f}")
    return 0


def cmd_evaluate_segmentation(args) -> int:
    import json

    from sewer_jax.segment.cleanup import OpeningCleanup
    from sewer_jax.segment.data import open_split
    from sewer_jax.segment.infer import evaluate_dataset, load_segmenter
    from sewer_jax.segment.metrics import format_confusion_table, format_object_table
    from sewer_jax.segment.objects import REPORT_OPTIONS

    config = _config(args)
    cfg = config.segment
    dataset = open_split(args.datasets, args.split)
    segmenter, meta, checkpoint = load_segmenter(args.checkpoint)
    cleanup = OpeningCleanup.from_config(cfg)
    report = config.report if cfg.objects == "report" else None
    scores = evaluate_dataset(segmenter, dataset, batch=cfg.tiles_per_batch,
                              seam_px=cfg.seam_px, iou_threshold=cfg.iou_threshold,
                              cleanup=cleanup, report=report,
                              progress=_progress("evaluate", "chunks"))
    folders = [str(folder) for folder in args.datasets]
    print(f"{args.split}: {scores['images']} chunks of {', '.join(folders)}, model {checkpoint}")
    if cleanup.enabled:
        print(f"labels cleaned as segment writes them: {', '.join(cleanup.absorbable)} inside an "
              f"opening (border >= {cleanup.border_fraction:g}) become the opening "
              f"(segment.absorb_border_fraction=0: the network's own)")
    calibration = meta.get("calibration")
    if calibration:  # its split scores better than the rest by construction: say so
        print(f"class priors calibrated on {calibration.get('split')} of "
              f"{', '.join(calibration.get('datasets', []))}")
    print(format_confusion_table(scores))
    if scores["mean_iou_image_mean"] is not None:
        print(f"mean IoU averaged per chunk (the paper's convention): "
              f"{scores['mean_iou_image_mean']:.3f}")
    if cfg.seam_px:
        print(f"columns within {cfg.seam_px} px of the seam: mean IoU "
              f"{scores['seam']['mean_iou']:.3f}; the rest: {scores['interior']['mean_iou']:.3f}")
    formed = ("as the report forms them: report.* clean-up, grouping, minimum area and "
              "confidence; segment.objects=components: every connected piece" if report is not None
              else "every 8-connected component")
    print(f"objects (IoU >= {cfg.iou_threshold:g}; {formed}):")
    print(format_object_table(scores["objects"]))
    if args.json:
        # "dataset" (one folder) as before; "datasets" lists them, pooled, one or several.
        named = {"dataset": folders[0]} if len(folders) == 1 else {}
        print(json.dumps({**named, "datasets": folders, "split": args.split,
                          "checkpoint": str(checkpoint),
                          "logit_offsets": meta.get("logit_offsets"),
                          "cleanup": cleanup.as_record(),
                          "object_settings": None if report is None else {
                              key: getattr(report, key) for key in REPORT_OPTIONS},
                          **scores}))
    return 0


def cmd_calibrate_segmentation(args) -> int:
    import json

    import numpy as np

    from sewer_jax.errors import InputError
    from sewer_jax.segment.calibrate import DEFAULT_STEP, collect_logits, fit_offsets
    from sewer_jax.segment.checkpoint import save_model
    from sewer_jax.segment.data import SegmentationDataset
    from sewer_jax.segment.infer import load_segmenter
    from sewer_jax.segment.metrics import CLASS_NAMES, finite_or_none

    if not (math.isfinite(args.limit) and args.limit >= DEFAULT_STEP):
        raise InputError(f"must be a finite number of logits of at least the grid step "
                         f"{DEFAULT_STEP}, got {args.limit}", key="--limit")
    cfg = _config(args).segment
    datasets = [SegmentationDataset(root, args.split) for root in args.datasets]
    segmenter, meta, checkpoint = load_segmenter(args.checkpoint)
    parts = [collect_logits(segmenter, dataset, pixel_stride=args.pixel_stride,
                            batch=cfg.tiles_per_batch, progress=_progress("logits", "chunks"))
             for dataset in datasets]
    result = fit_offsets(np.concatenate([p[0] for p in parts]),
                         np.concatenate([p[1] for p in parts]),
                         start=segmenter.logit_offsets, limit=args.limit)
    record = {"checkpoint": str(checkpoint), "datasets": [str(d) for d in args.datasets],
              "split": args.split, "chunks": sum(len(d) for d in datasets),
              "pixel_stride": args.pixel_stride, "pixels": result.pixels,
              "limit": args.limit, "fitted": [CLASS_NAMES[c] for c in result.fitted],
              "mean_iou_before": result.mean_iou_before,
              "mean_iou_after": result.mean_iou_after}
    out = save_model(args.out, segmenter.model, {**meta, "calibration": record,
                                                 "logit_offsets": result.offsets.tolist()})
    print(f"{'class':12s}{'offset':>8s}{'IoU before':>12s}{'after':>8s}")
    for c, name in enumerate(CLASS_NAMES):
        note = ("   (no true pixels: kept)" if c and c not in result.fitted else
                "   (at --limit)" if c and abs(result.offsets[c]) >= args.limit - 1e-9 else "")
        print(f"{name:12s}{result.offsets[c]:+8.2f}{result.iou_before[c]:12.3f}"
              f"{result.iou_after[c]:8.3f}{note}")
    print(f"mean IoU on the {record['chunks']} calibration chunks: "
          f"{result.mean_iou_before:.3f} -> {result.mean_iou_after:.3f} (score another split "
          f"with evaluate-segmentation --checkpoint {out})")
    print(f"wrote {out}")
    if args.json:
        print(json.dumps({**record, "out": str(out), "logit_offsets": result.offsets.tolist(),
                          "iou_before": [finite_or_none(v) for v in result.iou_before],
                          "iou_after": [finite_or_none(v) for v in result.iou_after]}))
    return 0


def cmd_evaluate_mosaic(args) -> int:
    import json

    from sewer_jax import io
    from sewer_jax.stitch.quality import evaluate_run

    config = _config(args)
    inspection = io.load_inspection(args.inspection)
    results = evaluate_run(args.run_dir, inspection, config, progress=_progress("stitch"),
                           log=lambda line: print(line, file=sys.stderr))
    print(f"{'':22s}" + "".join(f"{label[-16:]:>17s}" for label in results))
    for name, key in (("fidelity (NCC)", "fidelity"), ("local fidelity", "local_fidelity"),
                      ("seam ripple / wall", "seam_ripple"), ("ghosting", "ghosting")):
        print(f"{name:22s}" + "".join(f"{getattr(q, key):17.3f}" for q in results.values()))
    print(f"{'shift rows, cols':22s}" + "".join(f"{f'{q.shift_rows:+d}, {q.shift_cols:+d}':>17s}"
                                             for q in results.values()))
    if args.json:
        print(json.dumps({label: q.as_dict() for label, q in results.items()}))
    return 0


def cmd_train(args) -> int:
    from sewer_jax.segment import use_fast_cpu_kernels

    use_fast_cpu_kernels()  # before JAX starts: XLA reads its flags once
    from sewer_jax.config import dump_config_yaml
    from sewer_jax.segment.train import train

    config = _config(args)
    out = args.out if args.out is not None else Path(config.train.out)
    result = train(config.train, out, stop_after=args.steps_now,
                   config_text=dump_config_yaml(config))
    if result.step < config.train.steps:
        print(f"stopped at step {result.step} of {config.train.steps} (checkpoint saved; "
              f"run the same command to continue)")
    if result.val is not None:
        print(f"val mIoU {result.val['miou']:.3f} at step {result.step}")
    print(f"wrote {result.model_file} (steps {result.resumed_from} -> {result.step} in "
          f"{result.seconds:.0f} s)")
    return 0


def cmd_model_info(args) -> int:
    from flax import nnx

    from sewer_jax.segment.frrn import FRRN, layer_table, parameter_count
    from sewer_jax.segment.train import model_kwargs

    kwargs = model_kwargs(_config(args).train)
    model = FRRN(**kwargs, rngs=nnx.Rngs(0))
    print(f"FRRN {kwargs}, total stride {FRRN.total_stride}")
    print(f"{'layer':36s} {'kind':10s} {'scale':>5s} {'shape':>14s} {'params':>10s}")
    for row in layer_table(model):
        shape = "x".join(str(s) for s in row["shape"])
        print(f"{row['path']:36s} {row['kind']:10s} {'1/' + str(row['scale']):>5s} "
              f"{shape:>14s} {row['params']:10,d}")
    print(f"parameters: {parameter_count(model):,}")
    return 0


def cmd_info(args) -> int:
    from sewer_jax import io
    from sewer_jax.tracking.estimate import stage_configs
    from sewer_jax.tracking.features import resolution_scale

    config = _config(args)  # a bad --config or --set is found now, not an hour into a run
    inspection = io.load_inspection(args.inspection)
    # Decoding every frame would take as long as reading the run; the first and (unless it
    # is the end of a long video, whose frames are counted instead) the last find a folder of
    # the wrong camera, a wrong pattern or a truncated copy.
    frames = inspection.frames
    frames.check(thorough=True)
    for index in sorted({0, inspection.frame_count - 1 if frames.cheap_random_access else 0}):
        frames.read(index)
    camera = inspection.camera
    print(f"inspection  {inspection.root}")
    print(f"camera      {camera.model}, {camera.width}x{camera.height} px, circle "
          f"{float(camera.circle_diameter_px):g} px, fov {float(camera.fov_deg):g} deg")
    print(f"pipe        DN{inspection.diameter_mm:g}"
          + (f", {inspection.material}" if inspection.material else ""))
    print(f"frames      {inspection.frame_count} every {inspection.spacing_mm:g} mm "
          f"(~{(inspection.frame_count - 1) * inspection.spacing_mm / 1000:.2f} m driven)")
    features = stage_configs(config.tracking, inspection.spacing_mm)[0].for_camera(camera)
    print(f"tracking    {resolution_scale(camera):.2f} x the pixels per radian it was tuned "
          f"on: detection unroll of {features.cols} columns, blur {features.blur_px:.2f} px")
    if inspection.truth_dir is not None:
        print(f"truth       {inspection.truth_dir}")
    return 0


def cmd_config(args) -> int:
    from sewer_jax.config import dump_config_yaml

    print(dump_config_yaml(_config(args)), end="")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sewer-jax",
        description="Unrolled, stitched pipe-wall images from sewer-robot fisheye frames.")
    parser.add_argument("--version", action="version", version=f"sewer-jax {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    unroll = commands.add_parser(
        "unroll", help="unroll an inspection into poses.csv and a mosaic",
        description="Unroll every frame of INSPECTION onto the pipe wall and write poses.csv "
                    "plus the stitched mosaic (lighting-corrected, optimal seams, Poisson "
                    "blending; mosaic.png + mosaic.json; sections past stitch.section_m).")
    unroll.add_argument("inspection", metavar="INSPECTION", type=Path,
                        help="inspection folder (or its inspection.json)")
    unroll.add_argument("--out", metavar="DIR", type=Path, required=True, help="output folder")
    unroll.add_argument("--poses", metavar="estimated|axis|FILE", default="estimated",
                        help="'estimated' from the frames (default; also writes path.png and "
                             "tracking.json), 'axis' (camera on the pipe axis, the commercial "
                             "assumption) or a poses.csv, e.g. INSPECTION/truth/poses.csv")
    for step, what in (("lighting", "the per-frame lighting correction"),
                       ("seam", "the optimal seam (cut straight at the band boundary)"),
                       ("poisson", "the Poisson blending of the seams")):
        unroll.add_argument(f"--no-{step}", action="store_true",
                            help=f"switch off {what} (stitch.{step}=false), for comparison")
    _add_config_options(unroll)
    unroll.set_defaults(run=cmd_unroll)

    run = commands.add_parser(
        "run", help="the whole pipeline: poses, mosaic, labels, observations, report.html",
        description="Estimate the camera path, stitch the mosaic, segment it, list the "
                    "observations and write report.html into --out. Resumable: run it again "
                    "on the same folder and the finished stages are reused (run.json).")
    run.add_argument("inspection", metavar="INSPECTION", type=Path,
                     help="inspection folder (or its inspection.json)")
    run.add_argument("--out", metavar="DIR", type=Path, required=True, help="run folder")
    run.add_argument("--poses", metavar="estimated|axis|FILE", default="estimated",
                     help="camera poses: estimated from the frames (default), the axis "
                          "assumption, or a poses.csv")
    run.add_argument("--checkpoint", metavar="P", type=Path,
                     help="segmentation model (*.frrn; default: the shipped one)")
    for step in ("lighting", "seam", "poisson"):
        run.add_argument(f"--no-{step}", action="store_true", help=f"stitch without {step}")
    _add_config_options(run)
    run.set_defaults(run=cmd_run)

    demo = commands.add_parser(
        "demo", help="synthesise a 3 m inspection and run the whole pipeline on it",
        description="Render a synthetic 'paper' inspection (DN300 stoneware, JPEG q30, 5 cm "
                    "spacing; about 3 m) into OUT/inspection and run the whole pipeline on "
                    "it into OUT/run (like `sewer-jax run`); prints the estimated path's "
                    "errors against the truth and where report.html is. Resumable.")
    demo.add_argument("--out", metavar="DIR", type=Path, default=Path("demo-out"),
                      help="output folder (default: demo-out)")
    demo.add_argument("--frames", type=_int_at_least(2), default=60,
                      help="frames to render (default: 60, i.e. 2.95 m at 5 cm)")
    demo.add_argument("--size", type=_int_at_least(64), default=1024,
                      help="frame size in px (default: 1024)")
    demo.add_argument("--seed", type=_int_at_least(0), default=7,
                      help="synthetic world seed (default: 7)")
    _add_config_options(demo)
    demo.set_defaults(run=cmd_demo)

    synth = commands.add_parser(
        "synth", help="render a synthetic inspection with exact ground truth",
        description="Paint a sewer wall (nine classes), drive a robot through it and render "
                    "its fisheye frames with flash, noise and JPEG; writes an inspection folder "
                    "with truth/ (poses.csv, wall, labels, sections.json).")
    synth.add_argument("out", metavar="OUT", type=Path, help="inspection folder to create")
    synth.add_argument("--frames", type=_int_at_least(2), default=120,
                       help="frames to render (default: 120, i.e. 5.95 m at 5 cm)")
    synth.add_argument("--seed", type=_int_at_least(0), default=0,
                       help="the wall's and the drive's random seed (default: 0)")
    synth.add_argument("--preset", choices=("easy", "paper", "hard"), default="paper",
                       help="difficulty (default: paper: DN300 stoneware, JPEG q30, 5 cm)")
    synth.add_argument("--diameter-mm", type=float, help="pipe diameter, 200..500 (preset's)")
    synth.add_argument("--material", choices=("stoneware", "concrete"), help="(preset's)")
    synth.add_argument("--jpeg-quality", type=int, help="JPEG quality 1..100 (preset's)")
    synth.add_argument("--size", type=_int_at_least(64), default=1024,
                       help="frame size in px (default: 1024)")
    synth.add_argument("--spacing-mm", type=float, default=50.0,
                       help="nominal distance between frames (default: 50)")
    _add_config_options(synth)
    synth.set_defaults(run=cmd_synth)

    dataset = commands.add_parser(
        "synth-dataset", help="write a synthetic segmentation dataset (SPEC §7)",
        description="Paint N walls and cut them into 600x1200 chunks with labels, spread "
                    "over train/val/test (about 70/15/15; a wall never spans two splits).")
    dataset.add_argument("out", metavar="OUT", type=Path, help="dataset folder to create")
    dataset.add_argument("--walls", type=_int_at_least(3), required=True)
    dataset.add_argument("--seed", type=_int_at_least(0), required=True)
    dataset.add_argument("--length-m", type=float, default=24.0,
                         help="length of each wall (default: 24)")
    dataset.add_argument("--diameter-mm", type=float,
                         help="one diameter for all walls (default: each draws from 200..500)")
    _add_config_options(dataset)
    dataset.set_defaults(run=cmd_synth_dataset)

    evaluate = commands.add_parser(
        "evaluate-poses", help="compare an estimated camera path with the truth",
        description="Gauge-aligned (roll about and shift along the pipe axis removed) lateral, "
                    "axial and rotation errors of EST against TRUTH, median and max.")
    evaluate.add_argument("estimate", metavar="EST.csv", type=Path)
    evaluate.add_argument("truth", metavar="TRUTH.csv", type=Path)
    evaluate.add_argument("--json", action="store_true",
                          help="also print the numbers as one JSON object (last line)")
    _add_config_options(evaluate)
    evaluate.set_defaults(run=cmd_evaluate_poses)

    report = commands.add_parser(
        "report", help="observations (CSV/JSON) and report.html from a run folder",
        description="Find the objects of labels.png (wrap-aware, cleaned up), code them "
                    "(EN 13508-2, PACP) and write observations.csv, observations.json and a "
                    "self-contained report.html into RUN_DIR (and path.png from poses.csv "
                    "if that plot is missing).")
    report.add_argument("run_dir", metavar="RUN_DIR", type=Path,
                        help="run folder with mosaic.png/json and labels.png/json")
    report.add_argument("--inspection", metavar="INSPECTION", type=Path,
                        help="the inspection folder, for the pipe and frame summary")
    _add_config_options(report)
    report.set_defaults(run=cmd_report)

    segment = commands.add_parser(
        "segment", help="segment a run folder's mosaic (labels, overlay, confidence)",
        description="Segment RUN_DIR/mosaic.png (or its sections) with the FRRN and write "
                    "labels.png, overlay.png and confidence.png (+ sidecars) in the mosaic's "
                    "sections (SPEC §4-5).")
    segment.add_argument("run_dir", metavar="RUN_DIR", type=Path,
                         help="run folder with mosaic.png/json (e.g. from sewer-jax unroll)")
    segment.add_argument("--checkpoint", metavar="P", type=Path,
                         help="model file (*.frrn; default: the model shipped with sewer-jax)")
    _add_config_options(segment)
    segment.set_defaults(run=cmd_segment)

    evaluate_seg = commands.add_parser(
        "evaluate-segmentation", help="score the FRRN on a segmentation dataset (SPEC §7)",
        description="Segment every chunk of one split of DATASET(s) (several: pooled, "
                    "scored as one) and print the paper's "
                    "row-normalised confusion table with per-class and mean IoU, the seam "
                    "columns scored apart, and per-class object detection and false-positive "
                    "rates.")
    evaluate_seg.add_argument("datasets", metavar="DATASET", type=Path, nargs="+",
                              help="segmentation dataset folder(s) (SPEC §7), pooled")
    evaluate_seg.add_argument("--split", choices=("train", "val", "test", "all"), default="test",
                              help="which chunks (default: test)")
    evaluate_seg.add_argument("--checkpoint", metavar="P", type=Path,
                              help="model file (*.frrn; default: the shipped model)")
    evaluate_seg.add_argument("--json", action="store_true",
                              help="also print every number as one JSON object (last line)")
    _add_config_options(evaluate_seg)
    evaluate_seg.set_defaults(run=cmd_evaluate_segmentation)

    calibrate = commands.add_parser(
        "calibrate-segmentation", help="fit the FRRN's class priors on labelled chunks",
        description="Fit one logit offset per class (the class priors; background's stays 0) "
                    "that maximises the mean IoU on one split of DATASET(s), and write the "
                    "model with them as OUT (its meta.logit_offsets, used by segment, run "
                    "and evaluate-segmentation). Fit on val; score on test.")
    calibrate.add_argument("datasets", metavar="DATASET", type=Path, nargs="+",
                           help="segmentation dataset folder(s) (SPEC §7), pooled")
    calibrate.add_argument("--split", choices=("train", "val", "test", "all"), default="val",
                           help="which chunks to fit on (default: val)")
    calibrate.add_argument("--checkpoint", metavar="P", type=Path,
                           help="model file (*.frrn; default: the shipped model)")
    calibrate.add_argument("--out", metavar="OUT", type=Path, required=True,
                           help="the calibrated model file to write (*.frrn)")
    calibrate.add_argument("--pixel-stride", metavar="N", type=_int_at_least(1), default=2,
                           help="use every N-th network row and column (default: 2)")
    calibrate.add_argument("--limit", metavar="L", type=float, default=4.0,
                           help="largest offset in either direction (default: 4)")
    calibrate.add_argument("--json", action="store_true",
                           help="also print every number as one JSON object (last line)")
    _add_config_options(calibrate)
    calibrate.set_defaults(run=cmd_calibrate_segmentation)

    quality = commands.add_parser(
        "evaluate-mosaic", help="mosaic quality against a synthetic inspection's true wall",
        description="Fidelity (NCC of the texture against the true wall, gauge-aligned; "
                    "local: per 0.25 m, each with its own shift), seam "
                    "ripple (row brightness the true wall does not explain, relative to the "
                    "wall's own) and ghosting (fidelity lost at the hand-overs) of RUN_DIR's "
                    "mosaic, beside the same stitching with the true poses and with the axis "
                    "assumption (made once under RUN_DIR/evaluate/).")
    quality.add_argument("run_dir", metavar="RUN_DIR", type=Path,
                         help="output folder of 'sewer-jax unroll'")
    quality.add_argument("inspection", metavar="INSPECTION", type=Path,
                         help="the synthetic inspection it was made from")
    quality.add_argument("--json", action="store_true",
                         help="also print the numbers as one JSON object (last line)")
    _add_config_options(quality)
    quality.set_defaults(run=cmd_evaluate_mosaic)

    train = commands.add_parser(
        "train", help="train the segmentation network (FRRN) on a dataset",
        description="Train the FRRN on the train split of train.dataset (SPEC §7) into "
                    "train.out: orbax checkpoints, metrics.jsonl, val mIoU, model.frrn. "
                    "Restarting the same command resumes from the newest checkpoint.")
    train.add_argument("config", metavar="CONFIG", type=Path,
                       help="YAML configuration with a train: section, e.g. "
                            "configs/train_synthetic.yaml")
    train.add_argument("--out", metavar="DIR", type=Path, help="run folder (default: train.out)")
    train.add_argument("--steps-now", metavar="N", type=_int_at_least(1),
                       help="stop after N more steps (with a checkpoint); run again to go on")
    train.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[],
                       dest="overrides", help="override one config value (repeatable)")
    train.set_defaults(run=cmd_train)

    model_info = commands.add_parser(
        "model-info", help="print the segmentation network's layers and parameter count",
        description="The FRRN that train.* (widths, FRRUs per level) describes: one row per "
                    "convolution and batch norm, then the parameter count.")
    _add_config_options(model_info)
    model_info.set_defaults(run=cmd_model_info)

    info = commands.add_parser(
        "info", help="validate an inspection folder and summarise it",
        description="Check INSPECTION's inspection.json, that every frame is there (a video's "
                    "frames are counted), that the first and (for frame files) the last decode "
                    "at the camera's size, and the configuration given; print a summary.")
    info.add_argument("inspection", metavar="INSPECTION", type=Path)
    _add_config_options(info)
    info.set_defaults(run=cmd_info)

    config = commands.add_parser("config", help="print the effective configuration as YAML")
    _add_config_options(config)
    config.set_defaults(run=cmd_config)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from sewer_jax.errors import SewerJaxError

    args = build_parser().parse_args(argv)
    _enable_compilation_cache()
    try:
        return args.run(args)
    except SewerJaxError as err:
        print(f"sewer-jax: error: {err}", file=sys.stderr)
        return EXIT_INPUT_ERROR
    except OSError as err:  # an output that cannot be written: a file in the way, no room
        where = f"{err.filename}: " if err.filename else ""
        print(f"sewer-jax: error: {where}{err.strerror or err}", file=sys.stderr)
        return EXIT_INPUT_ERROR
    except KeyboardInterrupt:
        print("sewer-jax: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
