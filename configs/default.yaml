# sewer-jax configuration: every section and every key, with its default value.
# A section or key left out keeps its default; override one key on the command line with
# --set section.key=value (the value is read as YAML: 600, 0.5, true, [1, 2]).
# Units follow the key's suffix: _m metres, _mm millimetres, _px pixels, _deg degrees.
# tests/test_config.py checks that this file lists every option and loads to the defaults;
# dump_config_yaml(Config()) in sewer_jax/config.py prints it afresh.

# Unrolling fisheye frames onto the pipe wall (SPEC §2).
unroll:
  # columns around the circumference (pixels are square: mm_per_px = pi * diameter_mm / cols; at most 20000, beyond what any fisheye resolves)
  cols: 1200
  # metres ahead of the camera where each frame's band of the plain mosaic starts (where the wall is sharpest)
  lookahead_m: 0.05
  # move the bands further ahead where the sensor crops the image circle (16:9), to where every frame sees the wall all round, so the crown and invert are not left black
  lookahead_auto: true
  # clock angle of column 0 in degrees (0 = crown, clockwise looking along the pipe)
  theta0_deg: 0.0
  # frames unrolled per jitted vmap batch (memory vs speed; at most 256)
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
  # RANSAC: a winner that puts min_inliers matches behind the wall has taken a body in front
  # of it (a root) for the wall; those matches are refitted alone and the refit kept if it
  # needs no hole and fits the odometer's step better
  pair_second_opinion: true
  # RANSAC: ... better by more than this fraction of the odometer's step (a true step strays by
  # a few per cent; a body taken for the wall is off by far more)
  pair_second_opinion_margin: 0.1
  # pair fits: weak pull of both cameras' tilts towards the axis (deg; 0 = none)
  pair_start_tilt_deg: 3.0
  # pair fits: weak pull of the lateral position towards the axis (fraction of the radius, 0 = none)
  pair_start_lateral: 0.1
  # global chain: scale of the Cauchy loss in its last round (mm; 2-3x an inlier's residual noise)
  robust_scale_mm: 1.0
  # pairs with fewer inlier matches are weak: their frames are bridged from the neighbours and flagged (at least RANSAC's 8-match subset: fewer cannot pin a pair's 10 unknowns)
  min_inliers: 12
  # global chain: robust reweighting rounds
  chain_rounds: 4
  # global chain: how firmly a weak pair (fewer than min_inliers) keeps its starting relative pose (1: a millimetre of wall motion costs as much as a millimetre of match residual)
  weak_prior_weight: 1.0
  # global chain: how firmly a still pair (the robot stood, a duplicate frame) keeps its two frames at one pose, as weak_prior_weight
  still_prior_weight: 100.0
  # global chain: the uncertainty reported for a weak pair's relative pose, which the odometer's guess bridges (mm of wall motion per component: how far a slip may put it off)
  bridge_sigma_mm: 10.0
  # matching: motions below this many detection-unroll pixels are fixed patterns, not the wall (3 px = 4.7 mm for DN300 at a 1000-px circle, 7.5 mm at 640 px: scale_to_camera; keep it below a wheel slip)
  min_shift_px: 3.0
  # frame pairs whose unrolls differ by less than this median grey level are still (a stop, a duplicate): no motion
  still_grey: 3.0
  # matching: search radius of the pose-guided round, which looks for the features of sparsely matched clock sectors where the pair's pose puts them (detection-unroll pixels; 0 = off)
  guided_px: 4.0
  # matching: search radius around where the axis and the odometer's spacing put a pair's features, for pairs whose own matches are too few for its pose or fewer than 48 (detection-unroll pixels; 0 = off)
  prior_px: 8.0
  # matching: where the flash meets the wall within this angle of its normal, keypoints do not vote for the motion and matches stay out of the pose solves (its highlights on glossy walls move with the camera; 20 = 55 mm for DN300; 0 = off)
  glint_incidence_deg: 20.0
  # matching: each accepted match is correlated once more within this radius with a brightness plane taken out of both patches of the log-brightness unrolls, so the flash falloff's tilt does not pull it (detection-unroll pixels; 0 = off)
  plane_polish_px: 1.0
  # matching: Gaussian sigma of the frame before the polish's log unroll, less than the rounds' 1.5: the polish moves a match by a pixel at most and a sharper patch locates it better (fisheye pixels of a 1000-px circle, see scale_to_camera; 0 = not blurred)
  polish_blur_px: 1.0
  # matching: the detection unroll's columns and the blurs follow the camera's resolution
  # (tuned on a 1000-px image circle over 185 deg: a smaller one unrolls coarser, so each
  # column spans as many fisheye pixels; a larger one keeps the columns and blurs more);
  # false: as for that circle
  scale_to_camera: true
  # global chain: motion prior, the sigma of the second difference of the camera's lateral position over three frames (mm at 5 cm spacing, scaled by the spacing squared; weighed against the matches' own noise; 0 = off)
  smooth_lateral_mm: 0.1
  # global chain: motion prior on the viewing direction, as smooth_lateral_mm (degrees)
  smooth_tilt_deg: 0.04
  # global chain: motion prior on the roll, as smooth_lateral_mm (degrees)
  smooth_roll_deg: 0.02
  # global chain: a second difference beyond about this many sigma is a jolt (a bump, a joint's step) that the motion prior lets go (Cauchy)
  smooth_outlier_sigma: 3.0
  # global chain: weigh the matches by their effective noise, from how each frame's two pairs disagree on its tilts and lateral position (errors a pair's matches share do not average out); scales the motion prior's say and the reported uncertainties
  calibrate_noise: true
  # flag a frame whose estimated step differs from the odometer's spacing by more than this fraction of it (slip, skipped frame)
  odometry_tolerance: 0.5

# Stitching frames into the pipe mosaic (SPEC §4).
stitch:
  # mosaics longer than this many metres are written in sections (mosaic-000.png, ...)
  section_m: 25.0
  # remove each frame's lighting falloff before stitching (per-column robust linear fit, the paper's step 1)
  lighting: true
  # cut consecutive frames along the optimal (dynamic programming) seam instead of a straight row
  seam: true
  # Poisson-blend a thin band around each seam
  poisson: true
  # rows each frame extends beyond its band on either side; the seam is searched in these 2 * overlap_px rows
  overlap_px: 12
  # Gaussian low-pass (pixels) before the lighting fit; strong, so spots and joints barely move the fit
  light_sigma_px: 8.0
  # fraction of each column's pixels (smallest residuals) kept by every refit of the robust lighting line
  light_keep: 0.7
  # refits of the lighting line, trimming the largest residuals each time
  light_iterations: 3
  # degree of the per-column lighting fit along the pipe (1 = the paper's line; 2 also takes the falloff's curvature)
  light_degree: 1
  # seam cost weight of the grey difference |I_n - I_n+1|/255
  seam_alpha: 1.0
  # seam cost weight of the squared row jump between neighbouring columns (divided by the overlap height)
  seam_beta: 0.5
  # rows on each side of the seam solved by Poisson blending
  poisson_band_px: 4
  # conjugate-gradient iterations of the Poisson solve (25: within 0.05 grey levels of converged for a 30-level step along a smooth seam; a jagged seam or a larger step needs more)
  poisson_iterations: 25

# Observations (objects in the label map) and the HTML inspection report (SPEC §6).
report:
  # square opening (erode, then dilate) applied to each area class before objects are counted, removing specks (px, odd; 1 = off; cracks are thinner than it and are only closed)
  opening_px: 3
  # square closing applied to every class, joining fragments of one object a pixel or two apart (px, odd; 1 = off)
  closing_px: 3
  # objects smaller than this wall area are dropped (cm2)
  min_area_cm2: 1.0
  # objects of confidence_classes whose mean segmentation confidence is below this are not
  # listed (0 = every object; a label map without its confidence: every object)
  min_confidence: 0.5
  # the classes min_confidence applies to (default: the defects; joints, connections and
  # shafts are the landmarks the report places defects by)
  confidence_classes: [residue, crack, root, obstacle, spalling]
  # pixels of one class closer than this are one object (m; pieces of a connection cut by a root, strands of one root, a broken crack)
  group_distance_m: 0.02
  # shaft pixels closer than this are one object (m): a manhole is one start or end node
  # however the network breaks up the edge of its opening
  shaft_group_distance_m: 0.3
  # a defect longer than this along the pipe is a continuous defect (m; German practice: 0.30)
  continuous_m: 0.3
  # an observation this close to a joint along the pipe is flagged at_joint (m)
  joint_distance_m: 0.05
  # size of the longer side of each observation's thumbnail in report.html (px)
  thumbnail_px: 160
  # wall shown around an observation in its thumbnail (m)
  thumbnail_margin_m: 0.05
  # columns of the mosaic as shown in report.html (the mosaic is shrunk by a whole factor to about this)
  mosaic_cols: 400
  # report.html embeds the mosaic as tiles of this many displayed rows (long pipes load and scroll smoothly)
  tile_rows: 1024
  # JPEG quality of the mosaic tiles and thumbnails
  jpeg_quality: 80

# Segmenting mosaics with the trained FRRN (sewer-jax segment, evaluate-segmentation).
segment:
  # mosaic rows per inference tile along the pipe (the training chunk's 600; a tile is the whole circumference)
  chunk_rows: 600
  # rows shared by neighbouring tiles; each keeps its centre, so every pixel has overlap_rows/2 rows of context
  overlap_rows: 150
  # tiles (or dataset chunks) per jitted network call
  tiles_per_batch: 4
  # opacity of the class colours in overlay.png
  overlay_alpha: 0.6
  # evaluate-segmentation also scores the columns this close to the seam (column 0 / cols-1) on their own (px; 0 = off)
  seam_px: 32
  # evaluate-segmentation: a predicted object detects a true one when their IoU is at least this
  iou_threshold: 0.3
  # evaluate-segmentation's objects: as the report forms its observations (report.opening_px,
  # closing_px, group_distance_m, shaft_group_distance_m, min_area_cm2, min_confidence,
  # confidence_classes; the truth grouped and sized alike) or every 8-connected component
  objects: report
  # a region of absorb_classes whose border is at least this fraction one opening class
  # (connection, shaft) becomes that class: patches the network labels inside an opening
  # (segment and evaluate-segmentation; 0 = off)
  absorb_border_fraction: 0.5
  # the classes whose regions an opening may absorb (any of these and joint)
  absorb_classes: [residue, crack, root, obstacle, spalling]

# Training the segmentation network (FRRN) on a SPEC §7 dataset: sewer-jax train.
train:
  # dataset folder (SPEC §7), or a list of them read as one; trains on their train/,
  # evaluates on their val/
  dataset: ''
  # run folder: checkpoints/, metrics.jsonl, model.frrn
  out: runs/frrn
  # optimiser steps in all (a resumed run continues to this)
  steps: 20000
  # images per step
  batch_size: 2
  # Adam learning rate (the paper's)
  learning_rate: 0.0001
  # the learning rate ramps linearly from learning_rate / warmup_steps to learning_rate over a
  # run's first steps (fine-tuning: fresh Adam moments make every first step full-size,
  # whatever the gradient's scale; 0 = no ramp)
  warmup_steps: 0
  # over a run's last steps the learning rate falls along a cosine to decay_to times itself (a
  # final phase of small steps settles the weights the constant rate keeps moving; 0 =
  # constant to the end)
  decay_steps: 0
  # the learning rate at a run's last step, as a fraction of learning_rate (with decay_steps)
  decay_to: 0.1
  # bootstrapped: mean cross-entropy of each image's hardest pixels
  loss: bootstrapped
  # fraction of pixels per image the bootstrapped loss keeps (the paper's 10 %)
  bootstrap_fraction: 0.1
  # network input rows, cols (multiples of 16, rows = cols / 2 like the 600 × 1200 chunks, which are resized to this)
  size: [256, 512]
  # circular padding around the pipe in every convolution
  wrap: true
  # batch norm normalises each image by its own statistics, in training and inference (false:
  # by the batch's, and by running averages in inference)
  per_image_statistics: true
  # FRRN filters at the first level of the pooling stream
  base_filters: 24
  # FRRN channels of the full-resolution residual stream
  residual_filters: 16
  # FRRUs per resolution level
  frrus_per_level: 3
  # repeat-factor sampling: chunks holding a class found in fewer than this fraction of the
  # train chunks are drawn sqrt(threshold / fraction) times as often (0 = every chunk alike)
  repeat_threshold: 0.0
  # seed of the initial weights and of the data order and flips
  seed: 0
  # start from this model.frrn's weights instead of random ones (fine-tuning; 'shipped' = the
  # bundled model); its architecture must match; a run with checkpoints resumes from them instead
  init_from: ''
  # steps per metrics.jsonl record and progress line
  log_every: 10
  # steps between checkpoints (and one at the end)
  checkpoint_every: 200
  # newest checkpoints kept
  keep_checkpoints: 2
  # steps between evaluations on the val split (0 = only at the last step)
  eval_every: 1000
  # also write the metrics as TensorBoard scalars to OUT/tensorboard/ (pip install
  # 'sewer-jax[tensorboard]')
  tensorboard: false
