"""Features on the unrolled wall and matches between consecutive frames (the paper's §2.2).

Why the unroll. Sewer walls are poorly textured and the frames heavily JPEG-compressed, and two
frames 5 cm apart see the same wall patch at very different incidence angles, so descriptors
computed on the raw fisheye images hardly match. Unrolled under the *axis assumption* (camera
on the pipe axis, ``R = I``), consecutive frames look nearly alike: the wall is metric there
(square pixels of ``π · D / cols`` mm), and the true, slightly off-axis pose only adds a
smooth, small warp plus a shift along the pipe. We therefore unroll each frame once, on the band
``[z_near, z_far)`` ahead of the camera where the wall is imaged sharpest (the outer ring of the
fisheye), detect keypoints and descriptors there (SIFT or ORB from OpenCV, on the grey unroll
with CLAHE because the walls are low-contrast), and map every keypoint back exactly: its unroll
coordinate is a wall point under the axis pose, which :meth:`FisheyeCamera.project` turns into
the fisheye pixel the unroll sampled, and :meth:`FisheyeCamera.unproject` into the camera ray
the pose solvers need. The unroll is padded circularly before detection, so keypoints on the
seam (column 0 ≡ column ``cols``) are found like any other.

What we measured (``benchmarks/features.py``, against the true poses) shaped the rest. On the
synthetic 'paper' walls (dark stoneware, JPEG quality 30) a wall patch that frame ``b`` sees
sharply, near the camera, frame ``a`` saw 5 cm further away through coarse JPEG blocks: at
1200 columns almost no descriptor's nearest neighbour is right and plain ratio-test matches
are essentially all wrong; at 600 columns (1.57 mm/px for DN300) the two views look alike
enough that the right partner is usually among a feature's few best descriptor matches, though
still rarely the best. Keypoint positions also repeat poorly. Hence:

Matching (after Furch & Eisert 2013, "An iterative method for improving feature matches"):

1. *Seeds by motion vote.* Each feature of ``a`` proposes its ``vote_candidates`` best
   descriptor matches in ``b``; each proposal votes (weight ``1/(1 + rank)``) for its
   displacement ``(Δrow, Δcol)`` in unroll coordinates, ``Δcol`` wrapped into
   ``[−cols/2, cols/2)`` (column ``cols−1`` neighbours column 0). Per clock sector (an
   off-axis, tilted camera moves the wall differently around the pipe) the mode of a
   3 × 3-smoothed histogram is the sector's motion; wrong proposals scatter, right ones pile
   up there. Motions below ``min_shift_px`` or, with ``forward``, towards larger rows are not
   counted: fixed patterns (JPEG blocks, the light falloff) match themselves at zero motion,
   and the camera travels along +z. Nor are candidates in b's glint zone
   (``glint_incidence_deg``): the flash's highlights there move with the camera, and a
   sector whose true partners lie there or beyond the band voted for their slow motion. A
   feature's best-ranked proposal within ``vote_radius_px`` of its sector's motion becomes a
   seed; two seeds on one feature of ``b`` keep the better descriptor distance.
2. *Correlation refinement.* Every seed is refined by normalised cross-correlation of a's
   patch (``patch_px``) around the feature, at its exact sub-pixel position, in b's unroll
   within ``refine_px`` of the proposal, on a ``refine_scale`` × finer unroll, with a
   sub-pixel parabola peak. Seeds below ``min_ncc`` are dropped, and so are those whose
   displacement disagrees by more than ``seed_tolerance_px`` with the median displacement of
   their ``neighbours`` nearest seeds (leave-one-out). The match in ``b`` is thus the
   correlation peak, not b's keypoint.
3. *Rounds* ``r = 1 … rounds``: every still-unmatched feature of ``a`` gets its displacement
   predicted as the median displacement of its ``neighbours`` nearest accepted matches
   (wrap-aware distances), and is searched (correlation as in 2) only within
   ``windows_px[r−1]`` of the prediction; it is accepted above ``min_ncc``. After each round
   all accepted matches are re-checked against their neighbours (leave-one-out median,
   tolerance ``max(window, seed_tolerance_px / 2)``), so a wrong early match is dropped once
   its neighbourhood is known. The window narrows round by round as the growing set of
   matches predicts the local motion ever better, which keeps the correlation search from
   locking onto look-alike texture nearby. A search whose outcome is known from the last
   round (its window inside the last one's, see :class:`_Searched`) is not repeated.

4. *Pose-guided round* (when a ``guide`` is given, e.g. the pair solver). Where the rounds
   left a clock sector nearly empty — a seamless stretch of wall, a sector whose motion vote
   found nothing — the neighbourhoods cannot reach it, yet those sectors are what pins a
   camera's lateral position and tilts down: matches on one side of the pipe leave the pose
   nearly degenerate. So the pair's pose is solved from the matches so far, every free feature
   of those sectors is predicted into b through the wall (ray → wall under pose a → camera
   b → b's unroll), and searched within ``guided_px`` of the prediction, accepted as in 2.;
   then all matches are re-checked against their neighbours once more. Where the rounds
   found too few matches for the pair's pose (a poorly textured pair whose seeds failed),
   or fewer than ``_GUIDE_MIN_MATCHES`` (a pose from a handful of matches, a few of them
   look-alikes, guides the search astray), the features of every sparse sector are first
   searched within ``prior_px`` of where a ``prior`` pose puts them (the axis and the
   odometer's spacing: consecutive frames move 5 cm along the pipe and little else), and
   the pose is solved from all matches so far.

5. *Polish* (``plane_polish_px``). Every match found so far is correlated once more close to
   where it is, with a brightness plane taken out of both patches. The flash at the lens
   lights the wall ahead of the two cameras differently, so the brightness tilts differently
   across a patch in the two views. A plain correlation follows that tilt part of the way,
   and it does so alike for all matches at one distance, which no robust loss removes. The
   polish correlates the logarithm of the grey unroll, not the CLAHE one the rounds use:
   the flash's falloff multiplies the wall's brightness, so in the logarithm it is a
   smooth term added to the texture, which the plane takes out to first order, and CLAHE's
   tone curves, which differ from tile to tile and so between the two views of a patch,
   are not in it.

Camera resolution. The sizes above in fisheye pixels (``blur_px``, ``polish_blur_px``) and the
detection unroll's ``cols`` were chosen on the synthetic lens at 1024 px (a 1000-px circle over
185°), where 600 columns take about three fisheye pixels each on the band. A camera that puts
fewer pixels on the wall (a 640-px circle, PAL-era video) unrolled at 600 columns is
upsampled: its keypoints and descriptors come from interpolation and JPEG blocks more than
from the wall, few seeds survive and the pose is a few times worse than its pixels allow.
:meth:`FeatureConfig.for_camera` (applied by :func:`match_sequence`, :func:`match_features`
and :func:`detect_all` unless ``scale_to_camera`` is off) therefore scales ``cols`` and the blurs by the camera's
pixels per radian against that lens (:func:`resolution_scale`), so every unroll column and
every patch spans the same fisheye pixels as on the reference; the sizes in unroll pixels
(patches, windows, radii) then keep their meaning in fisheye pixels. A camera with more pixels
keeps 600 columns (the tracker's speed) and scales only the blurs, so its unroll looks like the
reference's (benchmarks/RESULTS.md, session 29).

``rounds = 0`` gives the plain baseline instead (:func:`plain_config`): mutual nearest
neighbours passing Lowe's ratio test ``seed_ratio``; of the filters only the fixed-pattern one
(``min_shift_px``) applies, and, as for every pair, the glint zone is kept out of the slots.

The per-pair output is padded to a static ``max_matches`` (``M``) so the pose solvers have
static shapes; when more matches are found, the best-scoring ones are kept evenly around the
circumference. With ``glint_incidence_deg`` set, matches whose wall point frame b sees (and
its flash lights) within that angle of the wall normal are left out of the slots, though
they still seed and guide the matching: on a glossy wall (glazed, wet) the flash's
highlights sit there, and they move with the camera, not with the wall (see the option).
Numerics here are numpy/OpenCV; only the unroll runs in JAX.
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from sewer_jax.geometry import FisheyeCamera, Pose, wall_coords, wall_point
from sewer_jax.tracking.residuals import wall_hits
from sewer_jax.unroll import UnrollGrid, wall_to_pixels

DETECTORS = ("sift", "orb")
_PAD_COLS = 48          # circular padding of the unroll for detection across the seam
_MASK_ERODE_PX = 6      # keep descriptors off the border of the seen region
_SECTORS = 12           # clock sectors for spreading the kept matches around the pipe
CORRECT_MM = 2.0        # evaluate_matches: a match is correct within this wall distance
#: pixels per radian of incidence of the lens the tracker's pixel sizes were chosen on (the
#: synthetic camera at 1024 px: a 1000-px image circle over 185°; see resolution_scale)
REFERENCE_PX_PER_RADIAN = 1000.0 / math.radians(185.0)
_REFERENCE_INCIDENCE = math.radians(60.0)  # the middle of the detection band in DN300
_MIN_COLS = 2 * _PAD_COLS  # the wrap-around padding must not exceed the unroll

Progress = Callable[[int, int], None]
#: one pair's padded ``(rays_a [M, 3], rays_b [M, 3], mask [M])`` → the two frames' poses (any
#: common gauge), or None where they cannot be told (too few or inconsistent matches)
PairGuide = Callable[[np.ndarray, np.ndarray, np.ndarray], "tuple[Pose, Pose] | None"]
#: the poses a pair is assumed to have before any of its matches are known (e.g. both on the
#: axis, the odometer's spacing apart)
PairPrior = "tuple[Pose, Pose]"


# ---------------------------------------------------------------------- configuration
@dataclasses.dataclass(frozen=True)
class FeatureConfig:
    """Detection and matching settings (defaults chosen by ``benchmarks/features.py``).

    Attributes:
        detector: ``"sift"`` or ``"orb"``.
        max_features: keypoints kept per frame (strongest first).
        z_near_m, z_far_m, cols: the provisional unroll band ahead of the camera.
        blur_px: Gaussian sigma (fisheye pixels) applied to the frame before unrolling: it
            suppresses the JPEG 8×8 block edges, which sit at fixed fisheye pixels and so
            would match themselves in every pair (0 disables).
        min_shift_px: seed candidates that move less than this many unroll pixels are
            dropped as fixed patterns (JPEG blocks, the light falloff, lens dirt): the robot
            moves between frames. Keep it well below the frame spacing, and below a wheel
            slip's few millimetres (3 px ≈ 4.7 mm at the default DN300 / 600 columns, against
            a 50 mm spacing): a slip whose motion is filtered out has no matches, and the
            odometer, which kept counting, bridges it centimetres wrong. In pixels, so it
            grows in millimetres on a smaller camera (``scale_to_camera``: 7.5 mm at 640 px,
            where the fixed patterns are as many columns wide as at 1024).
        forward: the seeds' vote only counts motions towards smaller rows: the camera travels
            along +z (SPEC §1), so the wall ahead comes closer between frames. This halves the
            space wrong candidates can vote in and rules out the fixed patterns.
        clahe_clip: CLAHE clip limit on the grey unroll (0 disables it).
        clahe_tile_px: CLAHE tile size in unroll pixels.
        sift_contrast: SIFT ``contrastThreshold`` (low: the walls are poorly textured).
        orb_fast_threshold: ORB ``fastThreshold``.
        seed_ratio: Lowe ratio of the plain baseline (``rounds = 0``).
        vote_sectors: clock sectors that vote for their own motion.
        vote_bin_px: bin size of the motion histogram (unroll pixels).
        vote_radius_px: radius of the displacement vote that keeps the seeds moving with the
            dominant motion (unroll pixels; it must cover the spread of the true motion).
        vote_candidates: each feature's best descriptor matches that vote for the motion.
        patch_px: half-size of the correlation patch (unroll pixels).
        refine_px: correlation search radius around a seed's descriptor match.
        min_ncc: normalised cross-correlation a match needs.
        back_check_px: forward–backward correlation check tolerance (0 disables it).
        seed_tolerance_px: neighbour-consistency tolerance for seeds (unroll pixels).
        rounds: number of iterative rounds (0: seeds only).
        windows_px: search-window radius per round (narrowing), unroll pixels.
        neighbours: accepted matches used to predict a feature's displacement.
        refine_scale: resolution factor of the unroll the correlation refinement runs on:
            detection wants the coarse unroll (both frames of a pair then look alike), the
            2 mm accuracy wants finer pixels.
        reach_px: a feature is searched in a round only once its ``neighbours`` nearest
            accepted matches lie within this distance (unroll pixels).
        max_matches: static number of match slots per pair (``M``).
        still_grey: a pair is *still* (the robot did not move: a stop or a duplicated frame)
            when the median absolute difference of its two detection unrolls, over the wall
            both saw, is below this many grey levels. A move of even a millimetre shifts
            the texture by a pixel and differs by far more; sensor noise and JPEG alone stay
            below it. Matching skips still pairs: every match would sit at zero motion,
            where the fixed-pattern filter (``min_shift_px``) rejects it. Blank frames agree
            anywhere, so a pair whose unrolls have hardly any texture (median deviation
            under twice ``still_grey``) is never still: it is bridged.
        guided_px: search radius (unroll pixels) of the pose-guided round (module doc, 4.):
            features in clock sectors the rounds left with fewer than
            ``guided_sector_matches`` matches are searched around where the pair's pose
            puts them. 0 disables the round. It runs only where a ``guide`` is given
            (:func:`sewer_jax.tracking.estimate.estimate_poses` gives the pair solver).
        guided_sector_matches: see ``guided_px`` (of :data:`_SECTORS` sectors).
        glint_incidence_deg: matches whose partner in frame b lies where the flash (at the
            lens) meets the wall within this angle of its normal — the wall closer than
            ``radius · tan(angle)`` ahead of b, under the axis assumption — are kept out of the
            pair's slots (the pose solvers), though they seed the matching and the pose
            guide sees them; b's keypoints there do not vote for the seeds' motion. There a
            glossy wall (glazed stoneware, wet) shows the flash's highlights; they depend on
            the relief's slopes and on where the camera is, so they move with the camera
            rather than the wall, and correlation follows them part of the way: on the
            synthetic 'paper' walls the estimated camera sat ~1 mm too close to the axis
            (towards the crown), the steps came out ~0.6 % long, and a clock sector's vote
            could lock onto the highlights' slow motion. 20° (55 mm for DN300) removes most
            of that at a small cost in rotation; 18° does little, 26° costs more matches than
            it gains (benchmarks/RESULTS.md, session 9). 0 keeps every match.
        prior_px: search radius (unroll pixels) around where a ``prior`` pose puts the
            sparse sectors' features, for a pair whose own matches are too few for its pose
            or fewer than ``_GUIDE_MIN_MATCHES`` (module doc, 4.); wider than ``guided_px``:
            a camera off the axis or tilted, or a wheel slip, moves the wall a few
            millimetres from the prior. 0 disables it.
        plane_polish_px: once a pair's matches are found, each one's position in b is
            correlated once more within this radius (unroll pixels), with a brightness plane
            (constant, row and column ramp) taken out of a's patch and out of every window of
            b (:func:`_correlate_plane_free`), on the logarithm of the grey unroll
            (:func:`log_unroll`). The flash's falloff tilts the two views' brightness
            differently across a patch: a plain correlation's peak follows that tilt part of
            the way, by 0.04–0.1 px for a 1–2 % per pixel gradient, and does so alike for
            all matches at one distance ahead. The falloff is a factor, which the logarithm
            makes a term the plane removes. Acceptance keeps the plain
            correlation, because it relies on those low frequencies: taking the plane out of
            every search loses most matches (benchmarks/RESULTS.md, session 17). 0 disables
            it.
        polish_blur_px: Gaussian sigma (fisheye pixels) of the frame before its log unroll
            for the polish: less than ``blur_px``, which the rounds need against JPEG's
            block edges, since the polish only moves a match within ``plane_polish_px`` and
            a sharper patch locates it better (panel 0.59 mm at 1.5, 0.54 at 1.0;
            benchmarks/RESULTS.md, session 18). 0: not blurred.
        scale_to_camera: ``cols``, ``blur_px`` and ``polish_blur_px`` are the reference
            lens's (:data:`REFERENCE_PX_PER_RADIAN`); :func:`match_sequence`,
            :func:`match_features` and :func:`detect_all` scale them to the camera first
            (:meth:`for_camera`, module doc). False: use them as given (what
            :meth:`for_camera` returns).
    """

    detector: str = "orb"
    max_features: int = 3000
    z_near_m: float = 0.02
    z_far_m: float = 0.20
    cols: int = 600
    blur_px: float = 1.5
    min_shift_px: float = 3.0
    forward: bool = True
    clahe_clip: float = 2.0
    clahe_tile_px: int = 64
    sift_contrast: float = 0.01
    orb_fast_threshold: int = 5
    seed_ratio: float = 0.8
    vote_candidates: int = 8
    patch_px: int = 10
    refine_px: float = 3.0
    min_ncc: float = 0.7
    back_check_px: float = 0.35
    vote_bin_px: float = 4.0
    vote_sectors: int = 6
    vote_radius_px: float = 12.0
    seed_tolerance_px: float = 3.0
    rounds: int = 4
    windows_px: tuple[float, ...] = (4.0, 3.0, 2.0, 2.0)
    neighbours: int = 8
    reach_px: float = 40.0
    max_matches: int = 400
    refine_scale: int = 2
    still_grey: float = 3.0
    guided_px: float = 4.0
    guided_sector_matches: int = 12
    prior_px: float = 8.0
    glint_incidence_deg: float = 20.0
    plane_polish_px: float = 1.0
    polish_blur_px: float = 1.0
    scale_to_camera: bool = True

    def __post_init__(self) -> None:
        if self.detector not in DETECTORS:
            raise ValueError(f"detector must be one of {DETECTORS}, got {self.detector!r}")
        if self.rounds > len(self.windows_px):
            raise ValueError(f"rounds ({self.rounds}) exceeds the windows given "
                             f"({len(self.windows_px)})")
        if self.max_matches < 1 or self.max_features < 1 or self.neighbours < 1:
            raise ValueError("max_matches, max_features and neighbours must be positive")
        if not 0.0 <= self.glint_incidence_deg < 90.0:
            raise ValueError(f"glint_incidence_deg must lie in [0, 90), got "
                             f"{self.glint_incidence_deg}")
        if self.plane_polish_px < 0:
            raise ValueError(f"plane_polish_px must not be negative, got {self.plane_polish_px}")
        if self.polish_blur_px < 0:
            raise ValueError(f"polish_blur_px must not be negative, got {self.polish_blur_px}")

    def for_camera(self, camera: FisheyeCamera) -> "FeatureConfig":
        """These settings in ``camera``'s pixels (module doc, "Camera resolution"): ``cols``
        times the camera's :func:`resolution_scale` where it is below 1 (at least
        ``2 · _PAD_COLS``), both blurs times it; unchanged with ``scale_to_camera`` off.
        The result has ``scale_to_camera`` off, so applying it again changes nothing."""
        if not self.scale_to_camera:
            return self
        scale = resolution_scale(camera)
        cols = max(_MIN_COLS, round(self.cols * min(scale, 1.0)))
        return dataclasses.replace(self, cols=min(cols, self.cols), blur_px=self.blur_px * scale,
                                   polish_blur_px=self.polish_blur_px * scale,
                                   scale_to_camera=False)

    def grid(self, diameter_mm: float, scale: int = 1) -> UnrollGrid:
        """The provisional unroll grid of the detection band (``scale`` × its resolution)."""
        return UnrollGrid.for_pipe(diameter_mm, z_near_m=self.z_near_m, z_far_m=self.z_far_m,
                                   cols=self.cols * scale)


def resolution_scale(camera: FisheyeCamera) -> float:
    """How finely ``camera`` images the wall against the lens the tracker was tuned on: its
    pixels per radian of incidence out to 60° (the detection band's middle in a DN300 pipe),
    over :data:`REFERENCE_PX_PER_RADIAN`. For the equidistant model this is ``fx`` over the
    reference's focal length; a Kannala–Brandt lens counts its distortion up to 60°."""
    with jax.enable_x64(True):  # the reference lens must come out at exactly 1
        distorted = float(camera.distort(jnp.asarray(_REFERENCE_INCIDENCE, jnp.float64)))
    focal_px = 0.5 * (float(camera.fx) + float(camera.fy))
    return distorted / _REFERENCE_INCIDENCE * (focal_px / REFERENCE_PX_PER_RADIAN)


# ---------------------------------------------------------------------- data
@dataclasses.dataclass(frozen=True)
class Features:
    """Keypoints of one frame.

    Attributes:
        uv: fisheye pixel of each keypoint ``[N, 2]`` (x, y).
        rays: unit camera rays ``[N, 3]``.
        rc: fractional unroll coordinate ``[N, 2]`` (row, col), col in ``[0, cols)``.
        descriptors: ``[N, 128]`` float32 (SIFT) or ``[N, 32]`` uint8 (ORB).
        cols, rows: size of the unroll (``cols`` is the period of ``rc[:, 1]``).
        detector: which detector made the descriptors.
        image, seen: the enhanced unroll and its mask at ``scale`` × the detection
            resolution, padded by ``scale · _PAD_COLS`` wrapped columns on each side (for the
            correlation refinement of matches).
        log_image: the log-brightness unroll on the same pixels (:func:`log_unroll`), for
            the polish; None where there is no polish (it then correlates ``image``).
    """

    uv: np.ndarray
    rays: np.ndarray
    rc: np.ndarray
    descriptors: np.ndarray
    cols: int
    rows: int
    detector: str
    image: np.ndarray
    seen: np.ndarray
    scale: int = 1
    log_image: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.rc.shape[0])


@dataclasses.dataclass(frozen=True)
class Matches:
    """Matches of one pair: feature ``index_a[i]`` of frame a is seen at unroll coordinate
    ``rc_b[i]`` of frame b (a keypoint of b, or the correlation peak that refined one).

    ``score`` is the match quality in [0, 1] (normalised cross-correlation for refined matches,
    ``1 − ratio`` for plain ones), ``round`` the stage that accepted it (0: seed),
    ``per_round`` the number of matches after each stage.
    """

    index_a: np.ndarray
    rc_b: np.ndarray
    score: np.ndarray
    round: np.ndarray
    per_round: tuple[int, ...]

    def __len__(self) -> int:
        return int(self.index_a.shape[0])


@dataclasses.dataclass(frozen=True)
class MatchSet:
    """Matches of all consecutive pairs ``(k, k+1)``, padded to ``M`` slots per pair.

    Arrays are ``[K−1, M, ...]``; padded slots have ``mask`` False, zero uv and the ray
    ``(0, 0, 1)`` (finite for solvers that compute on every slot). ``still[k]`` marks pairs
    whose two frames show the wall at the same place (a stop, a duplicated frame): they have
    no matches, and their relative pose is the identity (see :func:`is_still`).
    """

    rays_a: np.ndarray
    rays_b: np.ndarray
    uv_a: np.ndarray
    uv_b: np.ndarray
    score: np.ndarray
    mask: np.ndarray
    counts: np.ndarray
    still: np.ndarray
    detect_ms: float = 0.0
    match_ms: float = 0.0


# ---------------------------------------------------------------------- detection
def grey_frame(frame: np.ndarray, blur_px: float = 0.0) -> np.ndarray:
    """uint8 grey frame from an 8-bit RGB or grey frame, Gaussian-blurred by ``blur_px``
    (see :attr:`FeatureConfig.blur_px`; 0: not blurred). Other dtypes are refused: a float
    frame in 0..1 or a 16-bit one would have been clipped to black or white in silence."""
    frame = np.asarray(frame)
    if frame.dtype != np.uint8:
        raise ValueError(f"tracking needs 8-bit frames (uint8, 0..255, as cameras and JPEG "
                         f"give them), got {frame.dtype}; scale and convert them first")
    grey = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY) if frame.ndim == 3 else frame
    return cv2.GaussianBlur(grey, (0, 0), blur_px) if blur_px > 0 else grey


def axis_unroll(frame: np.ndarray, camera: FisheyeCamera, diameter_mm: float,
                config: FeatureConfig, scale: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The grey unroll of the detection band under the axis assumption: ``(uint8, mask)``.

    ``scale`` multiplies the resolution (rows and columns): pixel ``(i, j)`` at scale 1 is
    pixel ``(s·i, s·j)`` at scale ``s``. It samples where :func:`sewer_jax.unroll.unroll`
    does for the axis pose, but through ``cv2.remap`` on maps made once per camera and grid:
    the axis pose is the same for every frame, and the remap costs a fraction of the
    unroll's time (bilinear weights in 1/32 pixel steps: grey levels within one of it).
    """
    return _remap_axis(grey_frame(frame, config.blur_px), camera, diameter_mm, config, scale)


def _remap_axis(grey: np.ndarray, camera: FisheyeCamera, diameter_mm: float,
                config: FeatureConfig, scale: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`axis_unroll` of a frame already made grey, in its dtype (uint8 or float32)."""
    map_x, map_y, mask = _axis_maps(camera, diameter_mm, config.grid(diameter_mm, scale))
    values = cv2.remap(grey, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.where(mask, values, 0).astype(grey.dtype), mask


_AXIS_MAPS: dict = {}   # (camera, diameter, grid) → the axis unroll's remap maps and mask
_AXIS_MAPS_KEPT = 8
_AXIS_MAPS_LOCK = threading.Lock()  # detection may run in several threads


def _axis_maps(camera: FisheyeCamera, diameter_mm: float, grid: UnrollGrid
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fixed-point ``cv2.remap`` maps of the axis unroll on ``grid`` and its mask (cached)."""
    leaves = tuple(tuple(np.ravel(np.asarray(leaf, np.float64)).tolist())
                   for leaf in jax.tree_util.tree_leaves(camera))
    key = (camera.model, camera.width, camera.height, leaves, float(diameter_mm), grid)
    with _AXIS_MAPS_LOCK:
        maps = _AXIS_MAPS.get(key)
        if maps is None:
            uv, valid = wall_to_pixels(camera, Pose.identity(), grid.at(0.0),
                                       diameter_mm / 2000.0)
            uv = np.asarray(uv, np.float32)
            map_x, map_y = cv2.convertMaps(uv[..., 0], uv[..., 1], cv2.CV_16SC2)
            maps = (map_x, map_y, np.asarray(valid))
            if len(_AXIS_MAPS) >= _AXIS_MAPS_KEPT:
                _AXIS_MAPS.pop(next(iter(_AXIS_MAPS)))
            _AXIS_MAPS[key] = maps
    return maps


def _enhance(image: np.ndarray, config: FeatureConfig, scale: int = 1) -> np.ndarray:
    """CLAHE: the walls are low-contrast and lit unevenly, so equalise locally."""
    if config.clahe_clip <= 0:
        return image
    tile = config.clahe_tile_px * scale
    tiles = (max(1, image.shape[1] // tile), max(1, image.shape[0] // tile))
    return cv2.createCLAHE(clipLimit=config.clahe_clip, tileGridSize=tiles).apply(image)


def _detector(config: FeatureConfig):
    if config.detector == "sift":
        return cv2.SIFT_create(nfeatures=config.max_features,
                               contrastThreshold=config.sift_contrast)
    return cv2.ORB_create(nfeatures=config.max_features, fastThreshold=config.orb_fast_threshold,
                          edgeThreshold=15, patchSize=31)


def _pad_circular(image: np.ndarray, pad: int = _PAD_COLS) -> np.ndarray:
    """The unroll with ``pad`` columns of wrap-around on each side (the seam is real)."""
    return np.concatenate([image[:, -pad:], image, image[:, :pad]], axis=1)


def _detect_on_unroll(padded: np.ndarray, padded_mask: np.ndarray, cols: int,
                      config: FeatureConfig) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints ``(row, col)`` ``[N, 2]`` and descriptors on a circularly padded unroll."""
    mask = cv2.erode(padded_mask.astype(np.uint8) * 255,
                     np.ones((2 * _MASK_ERODE_PX + 1,) * 2, np.uint8))
    keypoints, descriptors = _detector(config).detectAndCompute(padded, mask)
    if descriptors is None or not keypoints:
        width = 128 if config.detector == "sift" else 32
        dtype = np.float32 if config.detector == "sift" else np.uint8
        return np.zeros((0, 2)), np.zeros((0, width), dtype)
    xy = np.array([kp.pt for kp in keypoints], np.float64)
    response = np.array([kp.response for kp in keypoints])
    # Keep each seam keypoint once: the copy whose centre lies in the original columns.
    inside = (xy[:, 0] >= _PAD_COLS - 0.5) & (xy[:, 0] < _PAD_COLS + cols - 0.5)
    order = np.argsort(-response[inside], kind="stable")[:config.max_features]
    rc = np.stack([xy[inside, 1], xy[inside, 0] - _PAD_COLS], axis=1)[order]
    rc[:, 1] = np.mod(rc[:, 1], cols)
    return rc, descriptors[inside][order]


def _bucket(count: int) -> int:
    """A padded length for ``count`` points: few distinct shapes, so few compilations."""
    return max(256, 1 << max(0, count - 1).bit_length())


@jax.jit
def _wall_to_camera(rc: jax.Array, camera: FisheyeCamera, grid, radius) -> tuple[jax.Array, jax.Array]:
    theta, z = grid.coords_of(rc[:, 0], rc[:, 1])
    uv = camera.project(wall_point(theta, z, radius))
    return uv, camera.unproject(uv)


def unroll_to_camera(rc: np.ndarray, camera: FisheyeCamera, diameter_mm: float,
                     config: FeatureConfig) -> tuple[np.ndarray, np.ndarray]:
    """Unroll coordinates ``[N, 2]`` → fisheye pixels ``[N, 2]`` and unit rays ``[N, 3]``.

    The unroll coordinate is a wall point under the axis pose (camera at the origin, ``R = I``),
    so its camera-frame position is the wall point itself; projecting it gives exactly the
    pixel the unroll sampled.
    """
    count = len(rc)
    if count == 0:
        return np.zeros((0, 2)), np.zeros((0, 3))
    padded = np.zeros((_bucket(count), 2), np.float32)
    padded[:count] = rc
    uv, rays = _wall_to_camera(jnp.asarray(padded), camera, config.grid(diameter_mm).at(0.0),
                               jnp.float32(diameter_mm / 2000.0))
    return (np.asarray(uv, np.float64)[:count], np.asarray(rays, np.float64)[:count])


def detect(frame: np.ndarray, camera: FisheyeCamera, diameter_mm: float,
           config: FeatureConfig = FeatureConfig()) -> Features:
    """Keypoints of one fisheye frame, detected on its axis-assumption unroll, with ``config``
    as given (not scaled to the camera: :meth:`FeatureConfig.for_camera` first, as
    :func:`detect_all` does, for the settings the tracker uses)."""
    grey = grey_frame(frame, config.blur_px)
    image, mask = _remap_axis(grey, camera, diameter_mm, config, 1)
    padded = _enhance(_pad_circular(image), config)
    padded_mask = _pad_circular(mask)
    rc, descriptors = _detect_on_unroll(padded, padded_mask, config.cols, config)
    rc, keep = np.unique(np.round(rc, 2), axis=0, return_index=True)  # SIFT repeats a point
    descriptors = descriptors[keep]                                   # per orientation
    uv, rays = unroll_to_camera(rc, camera, diameter_mm, config)
    scale = config.refine_scale
    if scale > 1:
        fine, fine_mask = _remap_axis(grey, camera, diameter_mm, config, scale)
        padded = _enhance(_pad_circular(fine, _PAD_COLS * scale), config, scale)
        padded_mask = _pad_circular(fine_mask, _PAD_COLS * scale)
    log_image = None
    if config.plane_polish_px > 0:
        log_image = _pad_circular(log_unroll(frame, camera, diameter_mm, config, scale),
                                  _PAD_COLS * scale)
    return Features(uv=uv, rays=rays, rc=rc, descriptors=descriptors, cols=config.cols,
                    rows=config.grid(diameter_mm).rows, detector=config.detector,
                    image=np.where(padded_mask, padded, 0).astype(np.float32),
                    seen=padded_mask, scale=scale, log_image=log_image)


def log_unroll(frame: np.ndarray, camera: FisheyeCamera, diameter_mm: float,
               config: FeatureConfig, scale: int = 1) -> np.ndarray:
    """``100 · ln`` of the grey axis unroll at ``scale``, the frame blurred by
    ``config.polish_blur_px`` (float32, 0 outside the image; one unit is about 1 % of
    brightness). Blurred and sampled in floating point: the logarithm magnifies the rounding
    of dark pixels."""
    frame = np.asarray(frame, np.float32)
    grey = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY) if frame.ndim == 3 else frame
    if config.polish_blur_px > 0:
        grey = cv2.GaussianBlur(grey, (0, 0), config.polish_blur_px)
    values, mask = _remap_axis(grey, camera, diameter_mm, config, scale)
    return np.where(mask, 100.0 * np.log(np.maximum(values, 1.0)), 0.0).astype(np.float32)


# ---------------------------------------------------------------------- geometry helpers
def wrapped_delta(rc_to: np.ndarray, rc_from: np.ndarray, cols: int) -> np.ndarray:
    """``rc_to − rc_from`` (broadcasting) with the column difference wrapped into
    ``[−cols/2, cols/2)``: column ``cols−1`` is one pixel from column 0."""
    delta = np.asarray(rc_to, np.float64) - np.asarray(rc_from, np.float64)
    delta[..., 1] = np.mod(delta[..., 1] + cols / 2.0, cols) - cols / 2.0
    return delta


def _nearest(query: np.ndarray, anchors: np.ndarray, k: int, cols: int,
             exclude_self: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` anchors nearest each query point, wrap-aware (column ``cols−1`` is next to
    column 0): distances and indices ``[Q, k]``, nearest first.

    With ``exclude_self`` the queries are the anchors themselves and each one is left out of
    its own neighbours. A KD-tree, periodic in columns: the rounds ask this for thousands of
    features against thousands of matches, where the dense distance matrix cost most of the
    matching time.
    """
    def wrapped(points: np.ndarray) -> np.ndarray:
        points = np.array(points, np.float64).reshape(-1, 2)
        col = np.mod(points[:, 1], cols)
        points[:, 1] = np.where(col >= cols, col - cols, col)  # mod can round up to cols
        return points

    tree = cKDTree(wrapped(anchors), boxsize=[0.0, float(cols)])  # 0: rows do not wrap
    distance, index = tree.query(wrapped(query), k=k + int(exclude_self))
    distance, index = distance.reshape(len(query), -1), index.reshape(len(query), -1)
    if not exclude_self:
        return distance, index
    # Drop each query's own entry (not merely the first: a twin at the same place may lead).
    others = index != np.arange(len(query))[:, None]
    others[others.sum(axis=1) > k, -1] = False  # self was not among them: drop the farthest
    return distance[others].reshape(-1, k), index[others].reshape(-1, k)


def descriptor_distances(a: np.ndarray, b: np.ndarray, detector: str) -> np.ndarray:
    """All descriptor distances ``[Na, Nb]``: L2 for SIFT, Hamming for ORB."""
    if detector == "orb":
        bits_a = np.unpackbits(a, axis=1).astype(np.float32) * 2 - 1
        bits_b = np.unpackbits(b, axis=1).astype(np.float32) * 2 - 1
        return (bits_a.shape[1] - bits_a @ bits_b.T) / 2.0
    a, b = a.astype(np.float32), b.astype(np.float32)
    squared = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)
    return np.sqrt(np.maximum(squared, 0.0))


def predict_displacement(query: np.ndarray, anchors: np.ndarray, displacements: np.ndarray,
                         k: int, cols: int, exclude_self: bool = False) -> np.ndarray:
    """Median displacement ``[Q, 2]`` of the ``k`` anchors nearest each query point.

    With ``exclude_self`` the queries are the anchors themselves and each one's own
    displacement is left out (leave-one-out consistency check).
    """
    k = min(k, anchors.shape[0] - int(exclude_self))
    _, nearest = _nearest(query, anchors, k, cols, exclude_self)
    return np.median(displacements[nearest], axis=1)


def _consistent(rc_a: np.ndarray, rc_b: np.ndarray, k: int, cols: int,
                tolerance: float) -> np.ndarray:
    """Which matches move like their neighbours (bool ``[M]``); all True when too few."""
    if rc_a.shape[0] <= max(k // 2, 2):
        return np.ones(rc_a.shape[0], bool)
    displacement = wrapped_delta(rc_b, rc_a, cols)
    predicted = predict_displacement(rc_a, rc_a, displacement, k, cols, exclude_self=True)
    return np.linalg.norm(displacement - predicted, axis=1) <= tolerance


# ---------------------------------------------------------------------- matching
def _two_smallest(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per row: index of the smallest value, the smallest and the second smallest."""
    if values.shape[1] == 1:
        return np.zeros(values.shape[0], int), values[:, 0], np.full(values.shape[0], np.inf)
    part = np.argpartition(values, 1, axis=1)[:, :2]
    first = np.take_along_axis(values, part, axis=1)
    swap = first[:, 1] < first[:, 0]
    best = np.where(swap, part[:, 1], part[:, 0])
    return best, np.min(first, axis=1), np.max(first, axis=1)


def seed_matches(distance: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mutual nearest neighbours passing Lowe's ratio test: ``(index_a, index_b, ratio)``."""
    if distance.shape[0] == 0 or distance.shape[1] == 0:
        empty = np.zeros(0, int)
        return empty, empty, np.zeros(0)
    best, d1, d2 = _two_smallest(distance)
    back = np.argmin(distance, axis=0)
    r = d1 / np.maximum(d2, 1e-9)
    keep = (back[best] == np.arange(distance.shape[0])) & (r < ratio)
    return np.flatnonzero(keep), best[keep], r[keep]


def dominant_motion(displacement: np.ndarray, weight: np.ndarray, rows: int, cols: int,
                    bin_px: float) -> np.ndarray:
    """The displacement ``(Δrow, Δcol)`` most candidate pairs agree on (a Hough vote).

    ``displacement[P, 2]`` are wrapped candidate displacements with vote weights ``[P]``. On a
    poorly textured wall the best descriptor match is often wrong, but the right partner is
    usually among a feature's few best; wrong candidates scatter over the whole image while
    right ones pile up at the camera's motion, so the vote finds it even when most are wrong.
    The histogram wraps around the circumference and is smoothed over 3 × 3 bins.
    """
    row_bins = max(1, int(math.ceil(2 * rows / bin_px)))
    col_bins = max(1, int(math.ceil(cols / bin_px)))
    r = np.clip(((displacement[:, 0] + rows) / bin_px).astype(int), 0, row_bins - 1)
    c = np.mod(((displacement[:, 1] + cols / 2.0) / bin_px).astype(int), col_bins)
    votes = np.zeros((row_bins, col_bins))
    np.add.at(votes, (r, c), weight)
    smooth = sum(np.roll(np.roll(votes, dr, 0), dc, 1) for dr in (-1, 0, 1) for dc in (-1, 0, 1))
    peak_r, peak_c = np.unravel_index(np.argmax(smooth), smooth.shape)
    near = (np.abs(r - peak_r) <= 1) & (np.abs(np.mod(c - peak_c + col_bins // 2, col_bins)
                                                - col_bins // 2) <= 1)
    w = weight[near]
    return (displacement[near] * w[:, None]).sum(axis=0) / max(w.sum(), 1e-12)


def _candidates(a: np.ndarray, b: np.ndarray, detector: str, k: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each descriptor of a's ``k`` nearest in b: indices ``[Na, k]``, ranks ``[Na, k]`` and
    distances ``[Na, k]`` (as :func:`descriptor_distances`), nearest first.

    OpenCV's brute-force k-nearest search (popcount for ORB) does in one pass what the dense
    distance matrix and a partial sort per row did in three; the distance matrix of a pair
    was a fifth of its matching time.
    """
    k = min(k, b.shape[0])
    norm = cv2.NORM_HAMMING if detector == "orb" else cv2.NORM_L2
    distance, index = cv2.batchDistance(a, b, cv2.CV_32S if detector == "orb" else cv2.CV_32F,
                                        normType=norm, K=k)
    return index.astype(int), np.broadcast_to(np.arange(k), index.shape), distance


def _vote_seeds(a: Features, b: Features, rows: int,
                config: FeatureConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Seeds from the dominant motion, voted per clock sector: each feature's best-ranked
    candidate that moves with its sector.

    An off-axis, tilted camera moves the wall differently around the pipe (up to tens of
    pixels between the crown and the invert), so one global mode would fit only part of it;
    each sector votes among the features of twice its width around it.
    """
    cand, rank, cand_distance = _candidates(a.descriptors, b.descriptors, a.detector,
                                            config.vote_candidates)
    disp = wrapped_delta(b.rc[cand], a.rc[:, None, :], a.cols)
    moved = np.linalg.norm(disp, axis=-1) >= config.min_shift_px
    if config.forward:
        moved &= disp[..., 0] <= -config.min_shift_px
    # b's keypoints where the flash's highlights are do not vote: the highlights move with the
    # camera, and a sector's vote locked onto their slow motion (a quarter of the wall's).
    voting = ~in_glint_zone(b.rays, config)
    weight = (moved & voting[cand]) / (1.0 + rank)
    sectors = max(1, config.vote_sectors)
    width = a.cols / sectors
    ok = np.zeros(cand.shape, bool)
    for sector in range(sectors):
        offset = np.abs(wrapped_delta(a.rc, np.array([0.0, (sector + 0.5) * width]), a.cols)[:, 1])
        pool, core = offset <= width, offset <= width / 2
        if not weight[pool].any():
            continue
        centre = dominant_motion(disp[pool].reshape(-1, 2), weight[pool].ravel(), rows, a.cols,
                                 config.vote_bin_px)
        ok[core] = moved[core] & (np.linalg.norm(disp[core] - centre, axis=-1)
                                  <= config.vote_radius_px)
    first = np.where(ok.any(axis=1), np.argmax(ok, axis=1), -1)  # best-ranked candidate in range
    index_a = np.flatnonzero(first >= 0)
    index_b = cand[index_a, first[index_a]]
    d1 = cand_distance[index_a, first[index_a]]
    keep = _resolve_conflicts(index_a, index_b, d1)
    return index_a[keep], index_b[keep], d1[keep]


def _resolve_conflicts(index_a: np.ndarray, index_b: np.ndarray, cost: np.ndarray) -> np.ndarray:
    """Positions to keep so that every ``index_b`` appears once (the lowest cost wins)."""
    order = np.lexsort((cost, index_b))
    first = np.ones(order.shape[0], bool)
    first[1:] = index_b[order][1:] != index_b[order][:-1]
    return order[first]


def refine(a: Features, b: Features, rc_a: np.ndarray, guess_b: np.ndarray, radius: float,
           patch_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Where points ``rc_a [P, 2]`` of a's unroll lie in b's, by correlation:
    ``(rc_b [P, 2], ncc [P])``.

    The patch of a around each feature (sampled at its exact sub-pixel position) is searched in
    b within ``radius`` pixels of ``guess_b``; the sub-pixel peak of the normalised
    cross-correlation is the match. Keypoint positions on these walls repeat poorly (the
    texture is faint and the JPEG blocks sit differently in every frame), but the patch around
    one still correlates; this is what turns a rough guess into a match within a millimetre or
    two. It runs on the ``scale`` × finer unroll; ``radius`` and ``patch_px`` are in detection
    pixels. Peaks on the border of the search area, patches leaving the seen region and
    textureless patches get ``ncc = −1``.
    """
    rc_b, ncc, _ = _refine_with_maximum(a, b, rc_a, guess_b, radius, patch_px)
    return rc_b, ncc


def _refine_with_maximum(a: Features, b: Features, rc_a: np.ndarray, guess_b: np.ndarray,
                         radius: float, patch_px: int, plane_free: bool = False
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`refine`, and each search area's correlation maximum, on its border or not
    (NaN where none was computed)."""
    f = a.scale
    h, s = int(patch_px * f), int(math.ceil(radius * f))
    guess_b = np.array(guess_b, np.float64).reshape(-1, 2)
    guess_b[:, 1] = np.mod(guess_b[:, 1], b.cols)  # a predicted position may cross the seam
    out, ncc = guess_b.copy(), np.full(guess_b.shape[0], -1.0)
    best = np.full(guess_b.shape[0], np.nan)
    # A search area is centred on the nearest whole fine pixel of its guess: a slice of b's
    # unroll, not a bilinear resampling that would blur it by an amount that depends on the
    # guess's fraction; the peak's own sub-pixel offset is what places the match.
    at_a, at_b = np.asarray(rc_a, np.float64).reshape(-1, 2) * f, np.round(guess_b * f)
    candidates = np.flatnonzero(_inside(a, at_a, h) & _inside(b, at_b, h + s))
    if candidates.size == 0:
        return out, ncc, best
    pad, side = _PAD_COLS * f, 2 * h + 1
    templates = np.stack([cv2.getRectSubPix(a.image, (side, side), (c + pad, r))
                          for r, c in at_a[candidates]])
    textured = templates.std(axis=(1, 2)) >= 1.0  # a flat patch has nothing to find
    candidates, templates = candidates[textured], templates[textured]
    if candidates.size == 0:
        return out, ncc, best
    correlate = _correlate_plane_free if plane_free else _correlate
    scores = correlate(b.image, templates, at_b[candidates] + [0.0, pad], s)
    peak = np.argmax(scores.reshape(candidates.size, -1), axis=1)
    best[candidates] = scores.reshape(candidates.size, -1)[np.arange(candidates.size), peak]
    pr, pc = np.divmod(peak, 2 * s + 1)
    interior = (pr > 0) & (pr < 2 * s) & (pc > 0) & (pc < 2 * s)  # a border peak may lie beyond
    j, pr, pc = np.flatnonzero(interior), pr[interior], pc[interior]
    kept = candidates[interior]
    row_offset = _parabola(scores[j, pr - 1, pc], scores[j, pr, pc], scores[j, pr + 1, pc])
    col_offset = _parabola(scores[j, pr, pc - 1], scores[j, pr, pc], scores[j, pr, pc + 1])
    out[kept, 0] = (at_b[kept, 0] + pr - s + row_offset) / f
    out[kept, 1] = (at_b[kept, 1] + pc - s + col_offset) / f
    ncc[kept] = scores[j, pr, pc]
    out[:, 1] = np.mod(out[:, 1], b.cols)
    return out, ncc, best


_WORKERS = ThreadPoolExecutor(max_workers=max(1, min(4, os.cpu_count() or 1)))
_CHUNK = 64  # correlations per task: enough to amortise the hand-over
_IN_FLIGHT = 3  # pairs matched concurrently (see _match_pairs)
_PRIOR_TRIES = 4  # re-centrings of the prior round (see prior_round)
_PRIOR_MIN_MATCHES = 12  # fewer found by the prior round: look-alikes (see prior_round)
_GUIDE_MIN_MATCHES = 48  # fewer from the rounds: the prior round first (see _pair_entry)
_STILL_TEXTURE = 2.0  # is_still: the unrolls' median deviation must be this many still_grey


def _correlate(image: np.ndarray, templates: np.ndarray, centres: np.ndarray,
               radius: int) -> np.ndarray:
    """NCC maps ``[P, 2·radius+1, 2·radius+1]`` of each template ``[P, S, S]`` (S odd) over the
    area of ``image`` around its centre ``[P, 2]`` (row, col; whole pixels)."""
    return _template_maps(image, templates, centres, radius, cv2.TM_CCOEFF_NORMED)


def _template_maps(image: np.ndarray, templates: np.ndarray, centres: np.ndarray, radius: int,
                   method: int, areas: np.ndarray | None = None) -> np.ndarray:
    """``cv2.matchTemplate(area, template, method)`` of each template over the area of
    ``image`` around its centre (whole pixels), the areas also written to ``areas [P, S+2r,
    S+2r]`` if given. An area reaching beyond the image repeats its border pixels.

    The maps are computed on the CPU's cores at once: OpenCV releases the GIL, and the
    correlations are most of the matching time.
    """
    side = templates.shape[1] + 2 * radius
    maps = np.empty((templates.shape[0], 2 * radius + 1, 2 * radius + 1), np.float32)

    def run(start: int) -> None:
        for j in range(start, min(start + _CHUNK, templates.shape[0])):
            row, col = centres[j]  # whole pixels and an odd side: an exact copy, no resampling
            area = cv2.getRectSubPix(image, (side, side), (col, row))
            maps[j] = cv2.matchTemplate(area, templates[j], method)
            if areas is not None:
                areas[j] = area

    list(_WORKERS.map(run, range(0, templates.shape[0], _CHUNK)))  # wait; re-raises errors
    return maps


def _plane_basis(side: int) -> np.ndarray:
    """Orthonormal constant, row ramp and column ramp over a ``side × side`` patch:
    ``[3, side, side]``. On a square grid centred ramps are orthogonal to each other and to the
    constant, so each is the normalised ramp itself."""
    r, c = np.mgrid[:side, :side].astype(np.float64) - (side - 1) / 2
    basis = np.stack([np.ones((side, side)), r, c])
    return basis / np.linalg.norm(basis.reshape(3, -1), axis=1)[:, None, None]


def _window_sums(values: np.ndarray, side: int) -> np.ndarray:
    """Sums of ``values [P, H, W]`` over every ``side × side`` window: ``[P, H−side+1,
    W−side+1]`` (float64).

    Separable: a band matrix of ones sums the columns of every window (one matrix product
    over all P at once), another its rows. The search areas are only a few windows wide, so
    this is far less work than the integral images it replaced (about a third of the time).
    """
    def band(length: int) -> np.ndarray:  # [length − side + 1, length]: ones over each window
        offset = np.arange(length)[None, :] - np.arange(length - side + 1)[:, None]
        return ((offset >= 0) & (offset < side)).astype(np.float64)

    count, height, width = values.shape
    by_cols = np.asarray(values, np.float64).reshape(-1, width) @ band(width).T
    return band(height) @ by_cols.reshape(count, height, -1)  # [P, rows_out, cols_out]


def _correlate_plane_free(image: np.ndarray, templates: np.ndarray, centres: np.ndarray,
                          radius: int) -> np.ndarray:
    """:func:`_correlate` with a brightness plane (constant, row and column ramp) taken out of
    the template and of every window: ``Σ T'W / (|T'| · |W − plane(W)|)``, the correlation of
    what is left once each side's best-fitting plane is removed. The windows' plane-free
    energies come from integral images, for all templates at once."""
    side_t = templates.shape[1]
    side = side_t + 2 * radius
    basis = _plane_basis(side_t)
    flat = templates.reshape(len(templates), -1).astype(np.float64)
    q = basis.reshape(3, -1)
    planeless = (flat - (flat @ q.T) @ q).reshape(templates.shape).astype(np.float32)
    norms = np.linalg.norm(planeless.reshape(len(templates), -1), axis=1)
    areas = np.empty((templates.shape[0], side, side), np.float32)
    numerators = _template_maps(image, planeless, centres, radius, cv2.TM_CCORR, areas)
    w = areas.astype(np.float64)
    rows, cols = np.mgrid[:side, :side].astype(np.float64)
    total = _window_sums(w, side_t)
    # Ramp moments about each window's centre (its centre row is offset + (side_t − 1) / 2).
    centre = np.arange(2 * radius + 1) + (side_t - 1) / 2
    moment_r = _window_sums(w * rows, side_t) - centre[:, None] * total
    moment_c = _window_sums(w * cols, side_t) - centre[None, :] * total
    ramp = np.sum((np.arange(side_t) - (side_t - 1) / 2) ** 2) * side_t  # Σ r² over a patch
    energy = (_window_sums(w * w, side_t) - total ** 2 / side_t ** 2
              - (moment_r ** 2 + moment_c ** 2) / ramp)
    return (numerators / (norms[:, None, None] * np.sqrt(np.maximum(energy, 1e-6)))
            ).astype(np.float32)


def plane_polished(a: Features, b: Features, matches: Matches, radius: float, patch_px: int
                   ) -> Matches:
    """``matches`` with every position in b re-correlated within ``radius`` by
    :func:`_correlate_plane_free`, on the two frames' log-brightness unrolls where they have
    them (``Features.log_image``; on the CLAHE ones the panel's lateral error is 0.63 mm
    against 0.54, benchmarks/RESULTS.md, session 18). A match keeps its place where that peak
    falls on the search border or where the patch cannot be correlated. There is
    deliberately no score gate: polishing only the matches with a high plane-free score
    (≥ ``min_ncc``) made the panel worse than no polish (0.74 mm against 0.71), since the
    polished and the unpolished then carry different biases (benchmarks/RESULTS.md,
    session 17)."""
    if not len(matches):
        return matches
    if a.log_image is not None and b.log_image is not None:
        a, b = (dataclasses.replace(f, image=f.log_image) for f in (a, b))
    rc, ncc, _ = _refine_with_maximum(a, b, a.rc[matches.index_a], matches.rc_b, radius,
                                      patch_px, plane_free=True)
    moved = np.linalg.norm(wrapped_delta(rc, matches.rc_b, a.cols), axis=1)
    polished = (ncc > -1.0) & (moved < radius)
    return dataclasses.replace(matches, rc_b=np.where(polished[:, None], rc, matches.rc_b))


def _parabola(before: np.ndarray, peak: np.ndarray, after: np.ndarray) -> np.ndarray:
    """Sub-pixel offsets of peaks from three samples each (−0.5 … 0.5; 0 where flat)."""
    before, peak, after = (np.asarray(v, np.float64) for v in (before, peak, after))
    denominator = before - 2.0 * peak + after
    curved = denominator < 0
    offset = 0.5 * (before - after) / np.where(curved, denominator, -1.0)
    return np.where(curved, np.clip(offset, -0.5, 0.5), 0.0)


def _inside(features: Features, rc: np.ndarray, half: int) -> np.ndarray:
    """Which squares of half-size ``half`` around points ``rc [P, 2]`` (fine pixels) were
    seen (corners and centre checked): bool ``[P]``."""
    pad = _PAD_COLS * features.scale
    seen = features.seen
    if half + 1 > pad:
        return np.zeros(rc.shape[0], bool)
    row, col = rc[:, 0], rc[:, 1]
    r0 = np.floor(row).astype(int) - half - 1
    r1 = np.ceil(row).astype(int) + half + 1
    ok = (r0 >= 0) & (r1 < seen.shape[0])
    c0 = np.floor(col).astype(int) + pad - half - 1
    c1 = np.ceil(col).astype(int) + pad + half + 1
    ok &= (c0 >= 0) & (c1 < seen.shape[1])
    r0, r1, c0, c1 = (np.where(ok, v, 0) for v in (r0, r1, c0, c1))
    centre_r, centre_c = np.where(ok, row.astype(int), 0), np.where(ok, col.astype(int) + pad, 0)
    return ok & seen[r0, c0] & seen[r0, c1] & seen[r1, c0] & seen[r1, c1] & seen[centre_r, centre_c]


def _plausible(a: Features, index_a: np.ndarray, rc_b: np.ndarray,
               config: FeatureConfig) -> np.ndarray:
    """Which matches move like a travelling camera: at least ``min_shift_px``, and (with
    ``forward``) towards smaller rows. Correlation, like the descriptors, can lock onto the
    fixed patterns that sit still in every frame."""
    motion = wrapped_delta(rc_b, a.rc[index_a], a.cols)
    ok = np.linalg.norm(motion, axis=-1) >= config.min_shift_px
    return ok & (motion[:, 0] <= -config.min_shift_px) if config.forward else ok


def _search(a: Features, b: Features, index_a: np.ndarray, guess_b: np.ndarray, radius: float,
            config: FeatureConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Refine guesses by correlation (:func:`refine`'s ``rc_b``, ``ncc``) and tell which
    pass: those that correlate well, move plausibly and correlate back — b's patch at the
    peak, searched in a, must lead back to a's feature within ``back_check_px`` (a
    look-alike found in b rarely points back to the start). Also returns each search's
    correlation maximum (:func:`_refine_with_maximum`)."""
    rc_b, ncc, best = _refine_with_maximum(a, b, a.rc[index_a], guess_b, radius,
                                           config.patch_px)
    ok = (ncc >= config.min_ncc) & _plausible(a, index_a, rc_b, config)
    if config.back_check_px > 0 and ok.any():
        back, back_ncc = refine(b, a, rc_b[ok], a.rc[index_a[ok]], config.refine_px,
                                config.patch_px)
        miss = np.linalg.norm(wrapped_delta(back, a.rc[index_a[ok]], a.cols), axis=1)
        ok[ok] = (back_ncc >= config.min_ncc) & (miss <= config.back_check_px)
    return rc_b, ncc, ok, best


def _accept(a: Features, b: Features, index_a: np.ndarray, guess_b: np.ndarray, radius: float,
            config: FeatureConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The guesses that pass :func:`_search`: ``(index_a, rc_b, ncc)``."""
    rc_b, ncc, ok, _ = _search(a, b, index_a, guess_b, radius, config)
    return index_a[ok], rc_b[ok], ncc[ok]


def _near_accepted(a: Features, free: np.ndarray, accepted: np.ndarray,
                   config: FeatureConfig) -> np.ndarray:
    """The free features with ``neighbours`` accepted matches within ``reach_px``: predicting
    the motion from far-away matches extrapolates it, so the others wait for a later round."""
    k = min(config.neighbours, accepted.size)
    distance, _ = _nearest(a.rc[free], a.rc[accepted], k, a.cols)
    return free[distance[:, -1] <= config.reach_px]


class _Searched:
    """The rounds' memory of their searches, so a later round does not repeat one.

    Each round searches every free feature of a near its predicted position; most of a
    poorly textured pair's features stay free, and the next round searched them again in a
    window narrowed by a pixel or not at all, around a prediction that had hardly moved.
    When the new window lies inside the last one (within ``_SLACK_PX``), the outcome is
    often known: a maximum below ``min_ncc``, on the border or not, means nothing in the
    smaller window reaches it either, and a strong interior peak inside the new window is
    again the smaller window's maximum, so it moves, points back and correlates as before.
    Such a peak, if it passed, is handed to the neighbour check again without correlating
    (its neighbours may have changed since they rejected it). A strong maximum on the
    window's border is searched again: narrowing the window to exclude a stronger
    look-alike next to the right peak is what the rounds are for.
    """

    _SLACK_PX = 0.5  # how far the new window may stick out (a guess rounds to its pixel)

    def __init__(self, count: int):
        self.guess = np.full((count, 2), np.nan)   # nan: never searched
        self.window = np.zeros(count)
        self.weak = np.zeros(count, bool)          # maximum below min_ncc
        self.peak = np.full((count, 2), np.nan)    # interior maximum at or above it
        self.score = np.zeros(count)
        self.passed = np.zeros(count, bool)        # ... that moved plausibly and pointed back

    def plan(self, index: np.ndarray, guess: np.ndarray, window: float, cols: int
             ) -> tuple[np.ndarray, np.ndarray]:
        """Of the features ``index`` with their new guesses: which to search and which to
        take from their last search (two bool masks; the rest would fail again)."""
        moved = np.abs(wrapped_delta(guess, self.guess[index], cols)).max(axis=1)
        contained = moved <= self.window[index] - window + self._SLACK_PX  # False: nan
        peak_inside = np.abs(wrapped_delta(self.peak[index], guess, cols)).max(axis=1) < window
        known = contained & (self.weak[index] | peak_inside)
        recall = known & peak_inside & self.passed[index]
        return ~known, recall

    def recalled(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The passed peaks of ``index`` as :func:`_accept` gives them."""
        return index, self.peak[index], self.score[index]

    def record(self, index: np.ndarray, guess: np.ndarray, window: float, rc_b: np.ndarray,
               ncc: np.ndarray, passed: np.ndarray, maximum: np.ndarray, min_ncc: float
               ) -> None:
        """Remember the searches of ``index`` around ``guess``: :func:`_search`'s output."""
        self.guess[index], self.window[index] = guess, window
        strong = ncc >= min_ncc
        self.weak[index] = maximum < min_ncc   # NaN (outside, textureless): not known
        self.peak[index] = np.where(strong[:, None], rc_b, np.nan)
        self.score[index], self.passed[index] = ncc, passed


def match_pair(a: Features, b: Features, config: FeatureConfig = FeatureConfig()) -> Matches:
    """Seeds, then ``config.rounds`` neighbourhood-constrained rounds (see the module doc).

    With ``rounds == 0`` this is the plain baseline: mutual nearest neighbours passing the
    ratio test ``seed_ratio``, nothing else.
    """
    if a.cols != b.cols or a.detector != b.detector:
        raise ValueError("features of a pair must come from the same unroll grid and detector")
    if config.rounds == 0 or len(a) == 0 or len(b) == 0:
        distance = descriptor_distances(a.descriptors, b.descriptors, a.detector)
        index_a, index_b, ratio = seed_matches(distance, config.seed_ratio)
        moved = np.linalg.norm(wrapped_delta(b.rc[index_b], a.rc[index_a], a.cols),
                               axis=1) >= config.min_shift_px
        index_a, index_b, ratio = index_a[moved], index_b[moved], ratio[moved]
        return Matches(index_a=index_a, rc_b=b.rc[index_b].reshape(-1, 2), score=1.0 - ratio,
                       round=np.zeros(index_a.shape[0], int), per_round=(int(index_a.size),))
    seed_a, seed_b, _ = _vote_seeds(a, b, a.rows, config)
    index_a, rc_b, score = _accept(a, b, seed_a, b.rc[seed_b], config.refine_px, config)
    keep = _consistent(a.rc[index_a], rc_b, config.neighbours, a.cols, config.seed_tolerance_px)
    index_a, rc_b, score = index_a[keep], rc_b[keep], score[keep]
    rounds = np.zeros(index_a.shape[0], int)
    per_round = [int(index_a.size)]
    searched = _Searched(len(a))
    for r in range(1, config.rounds + 1):
        window = config.windows_px[r - 1]
        free = np.setdiff1d(np.arange(len(a)), index_a)
        if free.size and index_a.size:
            free = _near_accepted(a, free, index_a, config)
        if free.size and index_a.size:
            motion = wrapped_delta(rc_b, a.rc[index_a], a.cols)
            guess = a.rc[free] + predict_displacement(a.rc[free], a.rc[index_a], motion,
                                                      config.neighbours, a.cols)
            search, recall = searched.plan(free, guess, window, a.cols)
            found_rc, found_ncc, passed, maximum = _search(a, b, free[search], guess[search],
                                                           window, config)
            searched.record(free[search], guess[search], window, found_rc, found_ncc, passed,
                            maximum, config.min_ncc)
            new_a, new_rc, new_score = (np.concatenate(pair) for pair in zip(
                (free[search][passed], found_rc[passed], found_ncc[passed]),
                searched.recalled(free[recall])))
            index_a = np.concatenate([index_a, new_a])
            rc_b = np.concatenate([rc_b, new_rc])
            score = np.concatenate([score, new_score])
            rounds = np.concatenate([rounds, np.full(new_a.size, r)])
        keep = _consistent(a.rc[index_a], rc_b, config.neighbours, a.cols,
                           max(window, config.seed_tolerance_px / 2))
        index_a, rc_b, score, rounds = index_a[keep], rc_b[keep], score[keep], rounds[keep]
        per_round.append(int(index_a.size))
    return Matches(index_a=index_a.astype(int), rc_b=rc_b.reshape(-1, 2), score=score,
                   round=rounds, per_round=tuple(per_round))


def plain_config(config: FeatureConfig = FeatureConfig(), ratio: float = 0.8) -> FeatureConfig:
    """The baseline: mutual nearest neighbours + Lowe's ratio test, no neighbourhoods and no
    polish (matches that move less than ``min_shift_px`` are still dropped, and the glint
    zone kept out of the slots); pass no guide to :func:`match_sequence` to leave out the
    pose-guided rounds as well."""
    return dataclasses.replace(config, seed_ratio=ratio, rounds=0, plane_polish_px=0.0)


# ---------------------------------------------------------------------- the pose-guided round
def clock_sector(col: np.ndarray, cols: int) -> np.ndarray:
    """Which of the :data:`_SECTORS` clock sectors unroll columns ``col`` lie in."""
    return np.minimum(np.floor(np.mod(col, cols) * _SECTORS / cols).astype(int), _SECTORS - 1)


@jax.jit
def _predicted_rc(rays_a: jax.Array, pose_a: Pose, pose_b: Pose, grid, radius) -> jax.Array:
    points = pose_b.apply_inverse(wall_hits(pose_a, rays_a, radius))  # in camera b
    # b's axis unroll samples the pixel of a wall point along the same ray from the origin.
    on_axis_wall = points * (radius / jnp.hypot(points[:, 0], points[:, 1]))[:, None]
    row, col = grid.pixel_of(*wall_coords(on_axis_wall))
    return jnp.stack([row, col], axis=-1)


def predict_rc(rays_a: np.ndarray, pose_a: Pose, pose_b: Pose, diameter_mm: float,
               config: FeatureConfig) -> np.ndarray:
    """Where the wall points a's rays ``[N, 3]`` see (under ``pose_a``) appear in b's
    detection unroll (``pose_b``): fractional ``(row, col)`` ``[N, 2]``."""
    count = len(rays_a)
    padded = np.tile(np.float32([1.0, 0.0, 0.0]), (_bucket(count), 1))  # meets the wall
    padded[:count] = rays_a
    as32 = lambda pose: Pose(jnp.asarray(pose.R, jnp.float32), jnp.asarray(pose.t, jnp.float32))  # noqa: E731
    rc = _predicted_rc(jnp.asarray(padded), as32(pose_a), as32(pose_b),
                       config.grid(diameter_mm).at(0.0), jnp.float32(diameter_mm / 2000.0))
    return np.asarray(rc, np.float64)[:count]


def sparse_sector_features(a: Features, matches: Matches, config: FeatureConfig) -> np.ndarray:
    """a's unmatched features in clock sectors with fewer than ``guided_sector_matches``
    matches (indices)."""
    counts = np.bincount(clock_sector(a.rc[matches.index_a, 1], a.cols), minlength=_SECTORS)
    free = np.setdiff1d(np.arange(len(a)), matches.index_a)
    return free[counts[clock_sector(a.rc[free, 1], a.cols)] < config.guided_sector_matches]


def guided_round(a: Features, b: Features, matches: Matches, pose_a: Pose, pose_b: Pose,
                 diameter_mm: float, config: FeatureConfig,
                 free: np.ndarray | None = None) -> Matches:
    """``matches`` plus the sparse sectors' features found where the poses predict them
    (module doc, 4.), all re-checked against their neighbours. ``free``: those features, if
    the caller has them already (:func:`sparse_sector_features`)."""
    free = sparse_sector_features(a, matches, config) if free is None else free
    if free.size == 0:
        return matches
    guess = predict_rc(a.rays[free], pose_a, pose_b, diameter_mm, config)
    found = _accept(a, b, free, guess, config.guided_px, config)
    return _merged(a, matches, found, config.guided_px, config)


def prior_round(a: Features, b: Features, matches: Matches, pose_a: Pose, pose_b: Pose,
                diameter_mm: float, config: FeatureConfig, free: np.ndarray) -> Matches:
    """``matches`` plus the features ``free`` (sorted indices, as
    :func:`sparse_sector_features` gives them) found within ``prior_px`` of where the prior
    poses put them (module doc, 4.), re-centred on what was found until it is centred.

    A wrong prior (a skipped frame: the wall moved twice the spacing) would otherwise still
    yield matches: on faint, smooth texture the correlation rises towards the true motion,
    and a slightly noisy slope peaks just inside the search area's border — consistently for
    every feature, so the neighbourhood check keeps them. Found matches whose median offset
    from the prediction is more than half the radius say the prior is off by that offset:
    the search moves by it and runs again (at most ``_PRIOR_TRIES`` times, else nothing is
    added). Fewer than ``_PRIOR_MIN_MATCHES`` found, out of every feature searched, are
    look-alikes around a wrong prior, not the wall: nothing is added either.
    """
    guess = predict_rc(a.rays[free], pose_a, pose_b, diameter_mm, config)
    for _ in range(_PRIOR_TRIES):
        found = _accept(a, b, free, guess, config.prior_px, config)
        if found[0].size < _PRIOR_MIN_MATCHES:
            return matches
        at = guess[np.searchsorted(free, found[0])]
        offset = np.median(wrapped_delta(found[1], at, a.cols), axis=0)
        if np.hypot(*offset) <= config.prior_px / 2:
            return _merged(a, matches, found, config.prior_px, config)
        guess = guess + offset
    return matches


def _merged(a: Features, matches: Matches, found: tuple[np.ndarray, np.ndarray, np.ndarray],
            radius_px: float, config: FeatureConfig) -> Matches:
    """``matches`` and the ``found`` ones of a pose-guided search, re-checked together
    against their neighbours; the new ones are counted as one more round."""
    new_a, new_rc, new_score = found
    index_a = np.concatenate([matches.index_a, new_a])
    rc_b = np.concatenate([matches.rc_b, new_rc])
    score = np.concatenate([matches.score, new_score])
    rounds = np.concatenate([matches.round, np.full(new_a.size, config.rounds + 1)])
    keep = _consistent(a.rc[index_a], rc_b, config.neighbours, a.cols,
                       max(radius_px, config.seed_tolerance_px / 2))
    return Matches(index_a=index_a[keep], rc_b=rc_b[keep], score=score[keep],
                   round=rounds[keep], per_round=matches.per_round + (int(keep.sum()),))


# ---------------------------------------------------------------------- padding, sequences
def select_spread(score: np.ndarray, col: np.ndarray, cols: int, limit: int) -> np.ndarray:
    """Indices of at most ``limit`` matches: best scores first, taken round-robin over clock
    sectors so a full pair still constrains the pose all around the pipe."""
    if score.shape[0] <= limit:
        return np.argsort(-score, kind="stable")
    sector = clock_sector(col, cols)
    order = np.lexsort((-score, sector))
    rank = np.empty(order.shape[0], int)
    starts = np.searchsorted(sector[order], np.arange(_SECTORS))
    rank[order] = np.arange(order.shape[0]) - starts[sector[order]]
    return np.lexsort((-score, rank))[:limit]


def in_glint_zone(rays: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """Which camera rays ``[N, 3]`` see the wall where the flash (at the lens) meets it within
    ``glint_incidence_deg`` of its normal, under the axis assumption: rays more than
    ``90° − glint_incidence_deg`` off the optical axis (none where the option is 0)."""
    rays = np.asarray(rays, np.float64).reshape(-1, 3)
    if config.glint_incidence_deg <= 0:
        return np.zeros(rays.shape[0], bool)
    return rays[:, 2] < math.sin(math.radians(config.glint_incidence_deg))


def pad_matches(a: Features, matches: Matches, camera: FisheyeCamera, diameter_mm: float,
                config: FeatureConfig) -> dict[str, np.ndarray]:
    """One pair's static slots ``[M, ...]`` (see :class:`MatchSet`), without the matches
    whose partner lies in b's glint zone (:func:`in_glint_zone`)."""
    limit = config.max_matches
    uv_b, rays_b = unroll_to_camera(matches.rc_b, camera, diameter_mm, config)
    outside = np.flatnonzero(~in_glint_zone(rays_b, config))
    pick = outside[select_spread(matches.score[outside], a.rc[matches.index_a[outside], 1],
                                 a.cols, limit)]
    n = pick.shape[0]
    out = {"rays_a": np.tile([0.0, 0.0, 1.0], (limit, 1)),
           "rays_b": np.tile([0.0, 0.0, 1.0], (limit, 1)),
           "uv_a": np.zeros((limit, 2)), "uv_b": np.zeros((limit, 2)), "score": np.zeros(limit),
           "mask": np.zeros(limit, bool)}
    out["rays_a"][:n], out["rays_b"][:n] = a.rays[matches.index_a[pick]], rays_b[pick]
    out["uv_a"][:n], out["uv_b"][:n] = a.uv[matches.index_a[pick]], uv_b[pick]
    out["score"][:n], out["mask"][:n] = matches.score[pick], True
    return out


def is_still(a: Features, b: Features, config: FeatureConfig = FeatureConfig()) -> bool:
    """Whether the two frames show the wall at the same place (see ``still_grey``).

    Only a wall with texture can tell: two blank frames (dark, fogged, over-exposed) agree
    wherever the robot is, so they are not called still (the pair is bridged instead)."""
    both = a.seen & b.seen
    if not both.any():
        return False
    seen_a, seen_b = a.image[both], b.image[both]
    # Every 16th pixel tells the texture's spread as well as all of them, at a sixteenth.
    texture = min(np.median(np.abs(x - np.median(x))) for x in (seen_a[::16], seen_b[::16]))
    if texture < _STILL_TEXTURE * config.still_grey:
        return False
    return bool(np.median(np.abs(seen_a - seen_b)) < config.still_grey)


def _pair_entry(a: Features, b: Features, camera: FisheyeCamera, diameter_mm: float,
                config: FeatureConfig, guide: PairGuide | None, prior: PairPrior | None = None
                ) -> dict[str, np.ndarray]:
    """One pair's padded matches and its still flag (a still pair gets no matches)."""
    still = is_still(a, b, config)
    matches = _no_matches() if still else match_pair(a, b, config)
    if guide is not None and config.guided_px > 0 and not still:
        # The guide solves from every match, those in the glint zone too: only the pose
        # solves that the slots feed are kept free of them.
        every = dataclasses.replace(config, glint_incidence_deg=0.0)

        def solved(found: Matches):
            padded = pad_matches(a, found, camera, diameter_mm, every)
            return guide(padded["rays_a"], padded["rays_b"], padded["mask"])

        free = sparse_sector_features(a, matches, config)
        use_prior = prior is not None and config.prior_px > 0
        # A pose from a handful of matches is not asked for where a prior can add more: a
        # few look-alikes among them (a sector's vote locked onto a wrong mode) bend it far
        # enough to guide the search to look-alikes all around the pipe.
        trusted = len(matches) >= _GUIDE_MIN_MATCHES or not use_prior
        poses = solved(matches) if free.size and trusted else None
        if poses is None and free.size and use_prior:
            # Too few matches for the pair's own pose: look where the prior puts them first.
            matches = prior_round(a, b, matches, *prior, diameter_mm, config, free)
            poses = solved(matches)
            free = sparse_sector_features(a, matches, config)
        if poses is not None and free.size:
            matches = guided_round(a, b, matches, *poses, diameter_mm, config, free)
    if config.plane_polish_px > 0:
        matches = plane_polished(a, b, matches, config.plane_polish_px, config.patch_px)
    return {**pad_matches(a, matches, camera, diameter_mm, config), "still": np.array(still)}


def _no_matches() -> Matches:
    return Matches(index_a=np.zeros(0, int), rc_b=np.zeros((0, 2)), score=np.zeros(0),
                   round=np.zeros(0, int), per_round=(0,))


def _stack_pairs(pairs: list[dict[str, np.ndarray]], detect_ms: float, match_ms: float
                 ) -> MatchSet:
    stacked = {key: np.stack([p[key] for p in pairs]) for key in pairs[0]}
    return MatchSet(**stacked, counts=stacked["mask"].sum(axis=1), detect_ms=detect_ms,
                    match_ms=match_ms)


_PAIR_WORKERS = ThreadPoolExecutor(max_workers=_IN_FLIGHT)


def _match_pairs(next_features: Callable[[int], Features], count: int, camera: FisheyeCamera,
                 diameter_mm: float, config: FeatureConfig, progress: Progress | None,
                 guide: PairGuide | None, prior: PairPrior | None = None
                 ) -> tuple[list[dict[str, np.ndarray]], float, float]:
    """Every consecutive pair of ``count`` frames matched, ``_IN_FLIGHT`` pairs at a time.

    ``next_features(k)`` gives frame k's features, in order. Pairs run concurrently: while
    one waits for its correlations (OpenCV, outside the GIL) another does its NumPy
    bookkeeping, which alone would leave a core idle (three in flight kept two cores busier
    than two: 1.77 against 1.68 busy, about 4 % faster). Each pair's result depends on its
    two frames only, so the concurrency does not change it. Returns the pairs in order and the
    seconds spent obtaining features and everything else (matching).
    """
    started = time.perf_counter()
    detect_seconds = 0.0

    def features_of(k: int) -> Features:
        nonlocal detect_seconds
        start = time.perf_counter()
        result = next_features(k)
        detect_seconds += time.perf_counter() - start
        return result

    pairs: list[dict[str, np.ndarray]] = []
    pending: deque = deque()

    def collect_oldest() -> None:
        pairs.append(pending.popleft().result())
        if progress is not None:
            progress(len(pairs), count - 1)

    previous = features_of(0)
    for k in range(1, count):
        current = features_of(k)
        pending.append(_PAIR_WORKERS.submit(_pair_entry, previous, current, camera, diameter_mm,
                                            config, guide, prior))
        previous = current
        while len(pending) >= _IN_FLIGHT:
            collect_oldest()
    while pending:
        collect_oldest()
    return pairs, detect_seconds, time.perf_counter() - started - detect_seconds


def match_features(features: Sequence[Features], camera: FisheyeCamera, diameter_mm: float,
                   config: FeatureConfig = FeatureConfig(),
                   progress: Progress | None = None, guide: PairGuide | None = None,
                   prior: PairPrior | None = None) -> MatchSet:
    """Matches of every consecutive pair of already detected frames (see :func:`match_sequence`;
    ``config`` as given to :func:`detect_all`, scaled to the camera alike)."""
    config = config.for_camera(camera)
    if len(features) < 2:
        raise ValueError(f"need at least 2 frames, got {len(features)}")
    other = [f.cols for f in features if f.cols != config.cols]
    if other:  # the rays would be placed on another unroll grid than they were found on
        raise ValueError(f"the features were detected on a {other[0]}-column unroll, these "
                         f"settings match on {config.cols} columns for this camera: detect "
                         f"them with the same settings (detect_all scales them alike)")
    pairs, _, match_seconds = _match_pairs(features.__getitem__, len(features), camera,
                                           diameter_mm, config, progress, guide, prior)
    return _stack_pairs(pairs, 0.0, 1000.0 * match_seconds / len(pairs))


def detect_all(frames: Sequence[np.ndarray], camera: FisheyeCamera, diameter_mm: float,
               config: FeatureConfig = FeatureConfig()) -> tuple[list[Features], float]:
    """Features of every frame and the mean detection time per frame (ms), with ``config``
    scaled to the camera (:meth:`FeatureConfig.for_camera`). Each holds its unroll (a few
    MB): for long inspections use the streaming :func:`match_sequence`."""
    config = config.for_camera(camera)
    start = time.perf_counter()
    features = [detect(frames[k], camera, diameter_mm, config) for k in range(len(frames))]
    return features, 1000.0 * (time.perf_counter() - start) / max(len(features), 1)


def match_sequence(frames: Sequence[np.ndarray], camera: FisheyeCamera, diameter_mm: float,
                   config: FeatureConfig = FeatureConfig(),
                   progress: Progress | None = None, guide: PairGuide | None = None,
                   prior: PairPrior | None = None) -> MatchSet:
    """Matches of every consecutive pair, each frame detected once and used for both pairs.

    ``frames`` is anything indexable with ``len`` (an :class:`~sewer_jax.io.FrameSource`, a
    list, an array ``[K, H, W(, 3)]``). ``progress(done, total)`` is called after each pair.
    ``guide`` (a pose solver, :data:`PairGuide`) enables the pose-guided round; it is called
    from the matching threads, so it must be thread-safe (jitted JAX functions are).
    ``prior`` (:data:`PairPrior`) lets that round start on pairs whose own matches are too
    few for the guide. Streams: only the features (with their unrolls) of the pairs in
    flight are held. The detection of the next frame overlaps the matching of the pairs
    before it, so
    ``detect_ms`` and ``match_ms`` are wall times of each, per frame and per pair.
    ``config`` is first scaled to the camera (:meth:`FeatureConfig.for_camera`).
    """
    config = config.for_camera(camera)
    count = len(frames)
    if count < 2:
        raise ValueError(f"need at least 2 frames, got {count}")
    pairs, detect_seconds, match_seconds = _match_pairs(
        lambda k: detect(frames[k], camera, diameter_mm, config), count, camera, diameter_mm,
        config, progress, guide, prior)
    return _stack_pairs(pairs, 1000.0 * detect_seconds / count,
                        1000.0 * match_seconds / (count - 1))


# ---------------------------------------------------------------------- evaluation
def match_errors_mm(rays_a: np.ndarray, rays_b: np.ndarray, pose_a: Pose, pose_b: Pose,
                    radius: float) -> np.ndarray:
    """Wall distance (mm) between where matched rays land under the given (true) poses."""
    with jax.enable_x64(True):
        def hits(pose: Pose, rays: np.ndarray) -> np.ndarray:
            pose64 = Pose(jnp.asarray(pose.R, jnp.float64), jnp.asarray(pose.t, jnp.float64))
            return np.asarray(wall_hits(pose64, jnp.asarray(rays, jnp.float64), radius))

        return 1000.0 * np.linalg.norm(hits(pose_a, rays_a) - hits(pose_b, rays_b), axis=-1)


def evaluate_matches(matches: MatchSet, truth_poses: Pose, radius: float,
                     tolerance_mm: float = CORRECT_MM) -> dict[str, float]:
    """Counts and correctness of a match set against the true poses.

    A match is correct when its two rays, intersected with the wall under the true poses,
    land within ``tolerance_mm`` of each other.
    """
    pairs = matches.mask.shape[0]
    valid = matches.mask
    errors = np.full(valid.shape, np.nan)
    for k in range(pairs):
        if valid[k].any():  # padded slots hold the axis ray, which never meets the wall
            errors[k, valid[k]] = match_errors_mm(
                matches.rays_a[k][valid[k]], matches.rays_b[k][valid[k]],
                Pose(truth_poses.R[k], truth_poses.t[k]),
                Pose(truth_poses.R[k + 1], truth_poses.t[k + 1]), radius)
    correct = valid & (np.nan_to_num(errors, nan=np.inf) <= tolerance_mm)
    total = int(valid.sum())
    return {
        "pairs": pairs,
        "matches": total,
        "matches_per_pair": total / pairs,
        "min_matches": int(valid.sum(axis=1).min()),
        "correct": int(correct.sum()),
        "correct_per_pair": float(correct.sum()) / pairs,
        "correct_fraction": float(correct.sum()) / total if total else float("nan"),
        "median_error_mm": float(np.median(errors[valid])) if total else float("nan"),
    }
