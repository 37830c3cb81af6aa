# Stage 1 of the segmentation model shipped in sewer_jax/segment/models/frrn-synthetic.frrn
# (stage 2: configs/train_synthetic_finetune.yaml, from this run's model.frrn):
#   sewer-jax synth-dataset data/synthetic --walls 10 --seed 0 --length-m 12
#   sewer-jax train configs/train_synthetic.yaml          (run again to resume)
# The shipped model is a CPU budget (1501 steps, see README "Segmentation"); on a GPU raise
# train.steps (the data order does not depend on it, so a longer run continues this one).
#
# The whole chain that made the shipped model, each stage from the one before (every
# config's header has its own commands and budget; stage 6 was trained and not kept). The
# later configs ask for more steps than were run: each stage was stopped at its checkpoint
# and exported with `sewer-jax train CONFIG --set train.steps=N`, N as listed:
#   1  train_synthetic.yaml           data/synthetic (10 walls, seed 0)   1501 steps, batch 1
#   2  train_synthetic_finetune.yaml  data/synthetic-b (30 walls, seed 1)  300 steps, batch 2
#   3  train_synthetic_stage3.yaml    data/synthetic-b                     100 (the wrap arm)
#   4  train_synthetic_stage4.yaml    data/synthetic-b                     325, per-image stats
#   5  train_synthetic_stage5.yaml    data/synthetic-b                     925, repeat factors
#   7  train_synthetic_stage7.yaml    data/synthetic-b                     850, fresh moments
#   8  train_synthetic_stage8.yaml    data/synthetic-b + -c (60, seed 2)   900, fresh moments
#   then: sewer-jax calibrate-segmentation data/synthetic data/synthetic-b data/synthetic-c \
#             --checkpoint runs/stage8/model.frrn --out frrn-synthetic.frrn
# A run that does not outlive its machine loses its Adam moments, so stages 6-9 start from
# the previous stage's shipped file (git show COMMIT:sewer_jax/segment/models/...).
train:
  dataset: data/synthetic
  out: runs/frrn-synthetic
  steps: 1501
  batch_size: 1
  learning_rate: 1.0e-4
  loss: bootstrapped
  bootstrap_fraction: 0.1
  size: [256, 512]
  wrap: true
  per_image_statistics: false  # stages 1-3 used the batch's statistics (stage 4: true)
  base_filters: 24
  residual_filters: 16
  frrus_per_level: 3
  seed: 0
  log_every: 10
  checkpoint_every: 50
  keep_checkpoints: 2
  eval_every: 0
