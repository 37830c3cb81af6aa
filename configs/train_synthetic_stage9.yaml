# Stage 9 of the segmentation model: more walls again. Stage 8's loss had not begun to fall
# on its 64 walls and its run's checkpoints (runs/stage8) did not outlive session 25's work
# area, so the shipped stage-8 weights (their calibrated class priors are not read) train on
# with fresh Adam moments, ramped like stages 7 and 8, on the train walls of data/synthetic-b,
# data/synthetic-c and a fourth seed, data/synthetic-d: 106 walls.
#   mkdir -p runs/stage8-900 && git show 8ca7dda:sewer_jax/segment/models/frrn-synthetic.frrn \
#       > runs/stage8-900/model.frrn
#   sewer-jax synth-dataset data/synthetic-b --walls 30 --seed 1 --length-m 12
#   sewer-jax synth-dataset data/synthetic-c --walls 60 --seed 2 --length-m 12
#   sewer-jax synth-dataset data/synthetic-d --walls 60 --seed 3 --length-m 12
#   sewer-jax train configs/train_synthetic_stage9.yaml      (run again to resume)
# Then calibrate on the val splits of all four datasets:
#   sewer-jax calibrate-segmentation data/synthetic data/synthetic-b data/synthetic-c \
#       data/synthetic-d --checkpoint runs/stage9/model.frrn --out frrn-synthetic.frrn
train:
  dataset: [data/synthetic-b, data/synthetic-c, data/synthetic-d]
  out: runs/stage9
  init_from: runs/stage8-900/model.frrn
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
  seed: 7
  log_every: 10
  checkpoint_every: 25
  keep_checkpoints: 2
  eval_every: 0
