# Stage 3 of the shipped segmentation model, and the wrap ablation (issue 6): one start, two arms.
#   sewer-jax train configs/train_synthetic_finetune.yaml --set train.steps=300
#       (stage 2 run on to 300 steps; it exports runs/frrn-synthetic-finetune/model.frrn)
#   cp runs/frrn-synthetic-finetune/model.frrn runs/stage3-300.frrn
#   sewer-jax train configs/train_synthetic_stage3.yaml                    (the wrap arm: shipped)
#   sewer-jax train configs/train_synthetic_stage3.yaml \
#       --set train.wrap=false --set train.out=runs/ablation-nowrap       (the no-wrap arm)
#   python benchmarks/segment_wrap.py data/synthetic --split val \
#       --model runs/ablation-wrap/model.frrn runs/ablation-nowrap/model.frrn
# Both arms start from the same weights with fresh Adam moments and see the same batches and
# flips (one seed); they differ only in the padding across the seam. The start was trained
# with wrap, so the no-wrap arm has 100 steps to get used to zeros there. A CPU budget (see
# benchmarks/RESULTS.md, "The shipped model"); on a GPU raise train.steps.
train:
  dataset: data/synthetic-b
  out: runs/ablation-wrap
  init_from: runs/stage3-300.frrn
  steps: 100
  batch_size: 2
  learning_rate: 1.0e-4
  loss: bootstrapped
  bootstrap_fraction: 0.1
  size: [256, 512]
  wrap: true
  per_image_statistics: false  # stages 1-3 used the batch's statistics (stage 4: true)
  base_filters: 24
  residual_filters: 16
  frrus_per_level: 3
  seed: 1
  log_every: 10
  checkpoint_every: 25
  keep_checkpoints: 2
  eval_every: 0
