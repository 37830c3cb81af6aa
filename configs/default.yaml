# sewer-jax configuration: every section and every key, with its default value.
# A section or key left out keeps its default; override one key on the command line with
# --set section.key=value (the value is read as YAML: 600, 0.5, true, [1, 2]).
# Units follow the key's suffix: _m metres, _mm millimetres, _px pixels, _deg degrees.
# tests/test_config.py checks that this file lists every option and loads to the defaults;
# dump_config_yaml(Config()) in sewer_jax/config.py prints it afresh.

# Unrolling fisheye frames onto the pipe wall (SPEC §2).
unroll:
  # columns around the circumference (pixels are square: mm_per_px = pi * diameter_mm / cols)
  cols: 1200
  # metres ahead of the camera where each frame's band of the plain mosaic starts (where the wall is sharpest)
  lookahead_m: 0.05
  # clock angle of column 0 in degrees (0 = crown, clockwise looking along the pipe)
  theta0_deg: 0.0
  # frames unrolled per jitted vmap batch (memory vs speed)
  batch_frames: 8
  # pixels at the edge of the image circle treated as invalid (bilinear interpolation needs a neighbour)
  interpolation_margin_px: 1.0

# Camera pose estimation: features, pairwise poses with RANSAC, the global chain.
tracking:
  # keypoint detector on the provisional unroll (chosen by benchmarks/features.py)
  detector: orb
  # keypoints kept per frame (strongest first)
  max_features: 3000
  # match slots per frame pair (static shape of the solvers)
  max_matches: 400
  # RANSAC: a match fits a pair's poses when its two wall points are this close (mm on the wall)
  pair_inlier_mm: 1.5
  # RANSAC: minimal subsets fitted per pair
  ransac_hypotheses: 128
  # global chain: scale of the Cauchy loss in its last round (mm; 2-3x an inlier's residual noise)
  robust_scale_mm: 1.0
  # pairs with fewer inlier matches are weak: their frames are bridged from the neighbours and flagged
  min_inliers: 12
  # global chain: robust reweighting rounds
  chain_rounds: 4

# Stitching frames into the pipe mosaic (SPEC §4).
stitch:
  # mosaics longer than this many metres are written in sections (mosaic-000.png, ...)
  section_m: 25.0
