# Stage 8 of the segmentation model: more walls. Session 23 found the val/test gap (0.69
# against 0.52-0.67) to be too few training walls, not too few steps at this budget, so the
# shipped stage-7 weights (their calibrated class priors are not read) train on with the 22
# train walls of data/synthetic-b and the 42 of a third seed, data/synthetic-c — walls
# neither training nor calibration has seen. Fresh Adam moments, ramped like stage 7.
#   mkdir -p runs/stage7-850 && git show 37543f2:sewer_jax/segment/models/frrn-synthetic.frrn \
#       > runs/stage7-850/model.frrn
#   sewer-jax synth-dataset data/synthetic-b --walls 30 --seed 1 --length-m 12
#   sewer-jax synth-dataset data/synthetic-c --walls 60 --seed 2 --length-m 12
#   sewer-jax train configs/train_synthetic_stage8.yaml      (run again to resume)
# A CPU budget (benchmarks/RESULTS.md, "Stage 8"): session 25 stopped it at its step-900
# checkpoint (93 min), exported it with --set train.steps=900 and shipped it calibrated on
# the three datasets' val splits:
#   sewer-jax calibrate-segmentation data/synthetic data/synthetic-b data/synthetic-c \
#       --checkpoint runs/stage8/model.frrn --out frrn-synthetic.frrn
# Its loss had not begun to fall on these 64 walls: resume it, or on a GPU raise train.steps.
train:
  dataset: [data/synthetic-b, data/synthetic-c]
  out: runs/stage8
  init_from: runs/stage7-850/model.frrn
  steps: 3000
  batch_size: 2
  learning_rate: 1.0e-4
  warmup_steps: 100
  loss: bootstrapped
  bootstrap_fraction: 0.1
  size: [256, 512]
  wrap: true
  per_image_statistics: true
  repeat_threshold: 0.25
  base_filters: 24
  residual_filters: 16
  frrus_per_level: 3
  seed: 6
  log_every: 10
  checkpoint_every: 25
  keep_checkpoints: 2
  eval_every: 0
