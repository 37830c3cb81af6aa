"""Ablations of the FRRN's weightless options: wrap padding at the seam, batch-norm statistics.

Each model given is scored on a dataset split (SPEC §7) twice: as it was trained, and with
the option ``--vary`` names switched — the same weights in a rebuilt FRRN
(:func:`sewer_jax.segment.frrn.with_options`). The columns within ``--seam-px`` of the seam
(column 0 meets column W−1) are scored apart from the interior.

``--vary wrap`` (the default): every convolution pads the seam circularly or with zeros.
Switching the padding at inference shows what the seam's neighbours are worth to a model
trained with them; the full ablation is a second model trained without wrap on the same budget
(``train.wrap: false``), scored here beside the first: pass both.

``--vary per_image_statistics``: every batch norm normalises by running averages or by each
image's own statistics (``train.per_image_statistics``).

    python benchmarks/segment_wrap.py DATASET [--split val] [--model P ...]
        [--vary wrap|per_image_statistics] [--json FILE]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common import write_results

# How each value of an option is printed: (trained, used at inference).
SETTING_NAMES = {"wrap": {True: "wrap", False: "zeros"},
                 "per_image_statistics": {True: "image", False: "running"}}


def score(model, dataset, seam_px: int) -> dict:
    from sewer_jax.segment.infer import evaluate_dataset

    result = evaluate_dataset(model, dataset, seam_px=seam_px)
    return {part: {"mean_iou": scores["mean_iou"], "pixel_accuracy": scores["pixel_accuracy"],
                   "per_class_iou": scores["per_class_iou"]}
            for part, scores in (("all", result), ("seam", result["seam"]),
                                 ("interior", result["interior"]))}


def main(argv=None) -> dict:
    from sewer_jax.segment.checkpoint import load_model, shipped_checkpoint
    from sewer_jax.segment.data import SegmentationDataset
    from sewer_jax.segment.frrn import with_options

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--split", default="val")
    parser.add_argument("--model", type=Path, nargs="+", help="model files (default: shipped)")
    parser.add_argument("--vary", choices=sorted(SETTING_NAMES), default="wrap")
    parser.add_argument("--seam-px", type=int, default=32)
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args(argv)

    dataset = SegmentationDataset(args.dataset, args.split)
    option, names = args.vary, SETTING_NAMES[args.vary]
    rows = []
    for path in args.model or [shipped_checkpoint()]:
        model, meta = load_model(path)
        trained = bool(getattr(model, option))
        for setting in (trained, not trained):
            used = model if setting == trained else with_options(model, meta["model"],
                                                                 **{option: setting})
            rows.append({"model": str(path), "option": option, "trained": trained,
                         "setting": setting, **score(used, dataset, args.seam_px)})
    print(f"{args.dataset} split {args.split} ({len(dataset)} chunks), mean IoU; "
          f"seam = the {args.seam_px} columns either side of column 0; option {option}")
    print(f"{'model':40s} {'trained':>8s} {'used':>8s} {'all':>7s} {'seam':>7s} "
          f"{'interior':>9s} {'seam/int.':>10s}")
    for r in rows:
        ratio = r["seam"]["mean_iou"] / r["interior"]["mean_iou"]
        print(f"{Path(r['model']).name:40s} {names[r['trained']]:>8s} "
              f"{names[r['setting']]:>8s} {r['all']['mean_iou']:7.3f} "
              f"{r['seam']['mean_iou']:7.3f} {r['interior']['mean_iou']:9.3f} {ratio:10.3f}")
    results = {"dataset": str(args.dataset), "split": args.split, "chunks": len(dataset),
               "seam_px": args.seam_px, "option": option, "rows": rows}
    write_results(args.json, results)
    return results


if __name__ == "__main__":
    main()
