# Stage 4 of the shipped segmentation model: stage 3 (configs/train_synthetic_stage3.yaml, its
# wrap arm) trained on with each image normalised by its own statistics (per_image_statistics),
# as inference then does. Stages 1-3 normalised by the batch's statistics (one or two images)
# and were evaluated with running averages; see benchmarks/RESULTS.md, "Per-image statistics".
#   sewer-jax train configs/train_synthetic_stage3.yaml      (stage 3: runs/ablation-wrap)
#   sewer-jax train configs/train_synthetic_stage4.yaml      (run again to resume)
# A CPU budget (see benchmarks/RESULTS.md, "The shipped model"): the session's run was stopped
# at a checkpoint and exported with --set train.steps=<that step>; on a GPU raise train.steps.
train:
  dataset: data/synthetic-b
  out: runs/stage4
  init_from: runs/ablation-wrap/model.frrn
  steps: 2000
  batch_size: 2
  learning_rate: 1.0e-4
  loss: bootstrapped
  bootstrap_fraction: 0.1
  size: [256, 512]
  wrap: true
  per_image_statistics: true
  base_filters: 24
  residual_filters: 16
  frrus_per_level: 3
  seed: 2
  log_every: 10
  checkpoint_every: 25
  keep_checkpoints: 2
  eval_every: 0
