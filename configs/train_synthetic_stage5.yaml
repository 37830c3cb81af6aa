# Stage 5 of the shipped segmentation model: stage 4 (configs/train_synthetic_stage4.yaml,
# exported at step 325) trained on with repeat-factor sampling (train.repeat_threshold): chunks
# holding a class seen in fewer than a quarter of the train chunks come more often — on
# data/synthetic-b obstacle x5.0, connection x2.3, shaft x1.5, spalling, residue and root
# x1.4 (the factors are recorded in the exported model's training.repeat_factors).
#   sewer-jax train configs/train_synthetic_stage4.yaml --set train.steps=325   (stage 4)
#   sewer-jax train configs/train_synthetic_stage5.yaml      (run again to resume)
# A CPU budget (see benchmarks/RESULTS.md, "Stage 5"): the run was stopped at its step-350
# checkpoint in session 16, resumed to its step-650 checkpoint in session 17 and to its
# step-925 checkpoint in session 18, exported with --set train.steps=925; on a GPU raise
# train.steps.
# The shipped model is that export with class priors fitted on both datasets' val splits:
#   sewer-jax calibrate-segmentation data/synthetic data/synthetic-b \
#       --checkpoint runs/stage5/model.frrn --out frrn-synthetic.frrn
train:
  dataset: data/synthetic-b
  out: runs/stage5
  init_from: runs/stage4/model.frrn
  steps: 2000
  batch_size: 2
  learning_rate: 1.0e-4
  loss: bootstrapped
  bootstrap_fraction: 0.1
  size: [256, 512]
  wrap: true
  per_image_statistics: true
  repeat_threshold: 0.25
  base_filters: 24
  residual_filters: 16
  frrus_per_level: 3
  seed: 3
  log_every: 10
  checkpoint_every: 25
  keep_checkpoints: 2
  eval_every: 0
