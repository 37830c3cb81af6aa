# Stage 1 of the segmentation model shipped in sewer_jax/segment/models/frrn-synthetic.frrn
# (stage 2: configs/train_synthetic_finetune.yaml, from this run's model.frrn):
#   sewer-jax synth-dataset data/synthetic --walls 10 --seed 0 --length-m 12
#   sewer-jax train configs/train_synthetic.yaml          (run again to resume)
# The shipped model is a CPU budget (1501 steps, see README "Segmentation"); on a GPU raise
# train.steps (the data order does not depend on it, so a longer run continues this one).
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
