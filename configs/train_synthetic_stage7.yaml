# Stage 7 of the segmentation model: the stage-5 weights (configs/train_synthetic_stage5.yaml,
# exported at step 925; the model shipped in session 18, commit 2f8cae0, whose calibrated class
# priors fine-tuning does not read) trained on with fresh Adam moments like stage 6, but with
# the learning rate ramped up over the first 100 steps (train.warmup_steps): stage 6 without
# the ramp lost the rare classes in its first few hundred full-size steps. Another seed.
#   git show 2f8cae0:sewer_jax/segment/models/frrn-synthetic.frrn > runs/stage5/model.frrn
#   sewer-jax train configs/train_synthetic_stage7.yaml      (run again to resume)
# A CPU budget (see benchmarks/RESULTS.md, "Stage 7"): session 21 stopped it at its step-850
# checkpoint and exported it with --set train.steps=850 (shipped); on a GPU raise train.steps.
# Session 23 ran it to 1100 (--set train.steps=1100 --set train.decay_steps=100): better on
# val, worse on both test splits, not shipped (RESULTS, "Stage 7 continued").
# The shipped model is the export with class priors fitted on both datasets' val splits:
#   sewer-jax calibrate-segmentation data/synthetic data/synthetic-b \
#       --checkpoint runs/stage7/model.frrn --out frrn-synthetic.frrn
train:
  dataset: data/synthetic-b
  out: runs/stage7
  init_from: runs/stage5/model.frrn
  steps: 2000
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
  seed: 5
  log_every: 10
  checkpoint_every: 25
  keep_checkpoints: 2
  eval_every: 0
