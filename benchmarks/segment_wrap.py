"""The wrap ablation: segmentation at the seam with and without wrap-around padding.

Each model given is scored on a dataset split (SPEC §7) twice: with the padding it was trained
with, and with the other one — the same weights, every convolution and pooling rebuilt with
circular (``wrap``) or zero (``no wrap``) padding across the seam. The columns within
``--seam-px`` of the seam (column 0 meets column W−1) are scored apart from the interior.

Switching the padding at inference shows what the seam's neighbours are worth to a model
trained with them; the full ablation is a second model trained without wrap on the same budget
(``train.wrap: false``), scored here beside the first: pass both.

    python benchmarks/segment_wrap.py DATASET [--split val] [--model P ...] [--json FILE]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common import write_results


def with_padding(model, architecture: dict, wrap: bool):
    """``model`` (an FRRN built with ``architecture``), its weights in an FRRN whose
    convolutions pad the seam circularly (``wrap``) or with zeros."""
    from flax import nnx

    from sewer_jax.segment.frrn import FRRN

    if model.wrap == wrap:
        return model
    rebuilt = FRRN(**{**architecture, "wrap": wrap}, rngs=nnx.Rngs(0))
    nnx.update(rebuilt, nnx.state(model))
    rebuilt.eval()
    return rebuilt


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

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--split", default="val")
    parser.add_argument("--model", type=Path, nargs="+", help="model files (default: shipped)")
    parser.add_argument("--seam-px", type=int, default=32)
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args(argv)

    dataset = SegmentationDataset(args.dataset, args.split)
    rows = []
    for path in args.model or [shipped_checkpoint()]:
        model, meta = load_model(path)
        trained_wrap = bool(model.wrap)
        for wrap in (trained_wrap, not trained_wrap):
            scores = score(with_padding(model, meta["model"], wrap), dataset, args.seam_px)
            rows.append({"model": str(path), "trained_wrap": trained_wrap, "wrap": wrap,
                         **scores})
    print(f"{args.dataset} split {args.split} ({len(dataset)} chunks), mean IoU; "
          f"seam = the {args.seam_px} columns either side of column 0")
    print(f"{'model':40s} {'trained':>8s} {'padding':>8s} {'all':>7s} {'seam':>7s} "
          f"{'interior':>9s} {'seam/int.':>10s}")
    for r in rows:
        ratio = r["seam"]["mean_iou"] / r["interior"]["mean_iou"]
        print(f"{Path(r['model']).name:40s} {'wrap' if r['trained_wrap'] else 'no wrap':>8s} "
              f"{'wrap' if r['wrap'] else 'zeros':>8s} {r['all']['mean_iou']:7.3f} "
              f"{r['seam']['mean_iou']:7.3f} {r['interior']['mean_iou']:9.3f} {ratio:10.3f}")
    results = {"dataset": str(args.dataset), "split": args.split, "chunks": len(dataset),
               "seam_px": args.seam_px, "rows": rows}
    write_results(args.json, results)
    return results


if __name__ == "__main__":
    main()
