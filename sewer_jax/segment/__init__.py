"""Defect segmentation of the unrolled pipe wall (FRRN, SPEC §5 classes): data, model, training,
evaluation and inference."""
