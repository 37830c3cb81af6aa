# Stage 2 of the segmentation model shipped in sewer_jax/segment/models/frrn-synthetic.frrn:
# the stage-1 model (configs/train_synthetic.yaml) trained further on 30 more walls.
#   sewer-jax synth-dataset data/synthetic-b --walls 30 --seed 1 --length-m 12
#   sewer-jax train configs/train_synthetic_finetune.yaml     (run again to resume)
# Stage 1's walls (seed 0) and these (seed 1) are drawn from different seeds, so both test
# splits are walls neither stage trained on. A CPU budget: 300 steps of batch 2 (200 in
# session 12, run on to 300 in session 13; see benchmarks/RESULTS.md, "The shipped model");
# on a GPU raise train.steps: a longer run continues this one. (Session 12 started it from the
# shipped stage-1 file, the same weights: --set
# train.init_from=sewer_jax/segment/models/frrn-synthetic.frrn before this stage. The run
# records its start in OUT/start.json; a resume does not read init_from again.)
# Stage 3 (configs/train_synthetic_stage3.yaml) starts from this run's export.
train:
  dataset: data/synthetic-b
  out: runs/frrn-synthetic-finetune
  init_from: runs/frrn-synthetic/model.frrn
  steps: 300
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
  checkpoint_every: 50
  keep_checkpoints: 2
  eval_every: 0
