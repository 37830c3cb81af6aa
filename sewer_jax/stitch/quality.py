"""How good a mosaic is, measured against the true wall of a synthetic inspection.

Three numbers, each comparing like with like (the rendered frames carry the flash, exposure and
JPEG; the true wall is the painted albedo, so only texture and relative brightness compare):

- **fidelity**: the normalised cross-correlation of the high-passed grey mosaic with the
  high-passed grey true wall on the same grid (1 = the same texture in the same place). The
  mosaic and the truth share the SPEC gauge (frame 0 at z = 0, roll 0); a small residual shift
  (``± max_shift_px`` rows and columns, columns periodic) is searched and the best kept.
- **seam ripple**: seams that jump in brightness add a ripple to the row-brightness profile
  (the mean grey of each row, high-passed along the pipe, relative to the mean brightness).
  The wall has a ripple of its own (joints, texture), which a faithful mosaic reproduces —
  with the renderer's relief shading even a little stronger than the painted albedo — so the
  seams' share is what the true wall's profile does not explain: the residual of the
  mosaic's profile after the least-squares fit ``a · truth`` (the gain ``a`` absorbs the
  rendering's contrast). ``seam_ripple`` is that residual's standard deviation relative to
  the true wall's ripple (below 1: seams ripple less than the wall itself); ``ripple`` and
  ``truth_ripple`` are the two profiles' own ripples, for reference.
- **local fidelity**: the same correlation in blocks of ``block_m`` (0.25 m) along the pipe,
  each with its own shift search (``± local_shift_px`` rows): how faithful the mosaic is
  locally, whatever the drift of the poses along the whole pipe (a path estimated a few
  centimetres short over two metres misplaces the far end, which the global number counts
  and this one does not).
- **ghosting**: misregistered frames show doubled or broken texture where they hand over. It
  is the loss of fidelity in the rows around the hand-over rows relative to the rows between
  them: ``1 − NCC(near seams) / NCC(elsewhere)`` (0 = seams as faithful as the bands).
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from sewer_jax.errors import InputError
from sewer_jax.geometry import WallGrid
from sewer_jax.stitch.lighting import grey as luma

# Texture is compared in a band of scales: finer than the lighting (8 px) and coarser than
# what the JPEG and the unroll interpolation keep (1.5 px).
_TEXTURE_SIGMAS_PX = (1.5, 8.0)


@dataclasses.dataclass(frozen=True)
class MosaicQuality:
    """The quality numbers of one mosaic (see the module docstring)."""

    fidelity: float
    local_fidelity: float
    seam_ripple: float
    ripple: float
    truth_ripple: float
    ghosting: float
    shift_rows: int
    shift_cols: int
    rows: int

    def as_dict(self) -> dict:
        """The numbers as JSON takes them: NaN (a mosaic with no texture) is None."""
        return {key: value if not isinstance(value, float) or math.isfinite(value) else None
                for key, value in dataclasses.asdict(self).items()}


def _grey(image: np.ndarray) -> np.ndarray:
    """Float32 luma as a NumPy array (the lighting stage's :func:`grey`, for OpenCV)."""
    return np.asarray(luma(np.asarray(image, np.float32)))


def _blur(image: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur, periodic around the circumference (columns), mirrored along the pipe."""
    pad = int(math.ceil(3 * sigma))
    wrapped = np.pad(image, ((0, 0), (pad, pad)), mode="wrap")
    return cv2.GaussianBlur(wrapped, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)[:, pad:-pad]


def high_pass(image: np.ndarray, sigmas: tuple[float, float] = _TEXTURE_SIGMAS_PX) -> np.ndarray:
    """The grey image's texture without lighting: a difference of Gaussians (the finest
    scale drops JPEG and interpolation noise, the coarsest the lighting)."""
    grey = _grey(image)
    return _blur(grey, sigmas[0]) - _blur(grey, sigmas[1])


def truth_rows(truth: np.ndarray, truth_grid: WallGrid, grid: WallGrid, margin: int,
               *, file=None) -> np.ndarray:
    """The true wall's grey rows at the axial positions of ``grid``'s rows, with ``margin``
    extra rows on either side: ``[rows + 2·margin, cols]`` float32.

    A mosaic starts where its first frame's band does, which is rarely on the true wall's
    pixel lattice, so its rows fall between the wall's; each is interpolated linearly from
    the two wall rows around it (taking the nearest one instead misregisters the two images
    by up to half a row, which the whole-pixel shift search cannot take back). The columns
    are turned to ``grid``'s ``theta0_deg``, which must differ from the wall's by whole
    columns.
    """
    if truth_grid.cols != grid.cols or not math.isclose(truth_grid.mm_per_px, grid.mm_per_px,
                                                        rel_tol=1e-6):
        raise InputError(f"the true wall's grid ({truth_grid.cols} columns, "
                         f"{truth_grid.mm_per_px:.4f} mm/px) differs from the mosaic's "
                         f"({grid.cols}, {grid.mm_per_px:.4f}); unroll with the same cols",
                         file=file, key="cols")
    turn = (grid.theta0_deg - truth_grid.theta0_deg) * grid.cols / 360.0
    if abs(turn - round(turn)) > 1e-6:
        raise InputError(f"the mosaic's columns start at {grid.theta0_deg:g} degrees, "
                         f"{turn:.3f} columns from the true wall's {truth_grid.theta0_deg:g}: "
                         "unroll with a theta0_deg a whole number of columns from it",
                         file=file, key="theta0_deg")
    start = (float(grid.z0_m) - float(truth_grid.z0_m)) / grid.m_per_px - margin
    first = math.floor(start + 1e-6)  # a row within 1e-6 of the lattice is on it
    weight = start - first if start - first > 1e-6 else 0.0
    count = grid.rows + 2 * margin
    last = first + count + (1 if weight else 0)
    if first < 0 or last > truth_grid.rows:
        raise InputError("the mosaic reaches beyond the true wall", file=file, key="z0_m")
    grey = np.roll(_grey(truth[first:last]), -int(round(turn)), axis=1)
    if not weight:
        return grey
    return (1.0 - weight) * grey[:count] + weight * grey[1:count + 1]


def _ncc(a: np.ndarray, b: np.ndarray, weight: np.ndarray) -> float:
    w = weight.astype(np.float32)
    total = w.sum()
    if total < 2:
        return float("nan")
    a = a - (a * w).sum() / total
    b = b - (b * w).sum() / total
    den = math.sqrt(float((a * a * w).sum()) * float((b * b * w).sum()))
    return float((a * b * w).sum() / den) if den > 0 else float("nan")


def best_shift(mosaic_hp: np.ndarray, truth_hp: np.ndarray, seen: np.ndarray,
               max_shift: int) -> tuple[float, int, int]:
    """``(NCC, rows, cols)`` of the best residual shift; ``truth_hp`` has ``max_shift`` extra
    rows on either side."""
    rows = mosaic_hp.shape[0]
    best = (float("nan"), 0, 0)  # NaN: nothing seen, no shift scores
    for dr in range(-max_shift, max_shift + 1):
        window = truth_hp[max_shift + dr: max_shift + dr + rows]
        for dc in range(-max_shift, max_shift + 1):
            score = _ncc(mosaic_hp, np.roll(window, -dc, axis=1), seen)
            if np.isfinite(score) and not score <= best[0]:
                best = (score, dr, dc)
    return best


def local_fidelity(mosaic_hp: np.ndarray, truth_hp: np.ndarray, seen: np.ndarray,
                   block_rows: int, max_shift: int) -> float:
    """Seen-weighted mean of the best-shift NCC of blocks of ``block_rows`` rows (a tail
    shorter than half a block joins the last one); ``truth_hp`` has ``max_shift`` extra rows
    on either side. NaN where nothing was seen."""
    total = mosaic_hp.shape[0]
    starts = list(range(0, max(total - block_rows // 2, 1), block_rows))
    scores, weights = [], []
    for row0, stop in zip(starts, starts[1:] + [total]):
        rows = slice(row0, stop)
        window = truth_hp[row0: stop + 2 * max_shift]
        score, _, _ = best_shift(mosaic_hp[rows], window, seen[rows], max_shift)
        if np.isfinite(score):
            scores.append(score)
            weights.append(float(seen[rows].sum()))
    return float(np.average(scores, weights=weights)) if scores else float("nan")


def row_ripple(image: np.ndarray, seen: np.ndarray, sigma_rows: float) -> np.ndarray:
    """The high-passed row-brightness profile, relative to the mean brightness ``[rows]``."""
    grey = _grey(image)
    counts = np.maximum(seen.sum(1), 1)
    profile = (grey * seen).sum(1) / counts
    smooth = cv2.GaussianBlur(profile[:, None].astype(np.float32), (1, 0), sigma_rows,
                              borderType=cv2.BORDER_REFLECT)[:, 0]
    return (profile - smooth) / max(float(profile.mean()), 1e-6)


def unexplained_ripple(profile: np.ndarray, truth_profile: np.ndarray) -> float:
    """Std of ``profile`` after removing its least-squares fit ``a · truth_profile``."""
    gain = float(profile @ truth_profile) / max(float(truth_profile @ truth_profile), 1e-12)
    return float(np.std(profile - gain * truth_profile))


def seam_rows_mask(rows: int, hand_over_rows: np.ndarray, half_width: int) -> np.ndarray:
    """Rows within ``half_width`` of any hand-over row."""
    edges = np.zeros(rows + 1, np.int64)
    centres = np.asarray(hand_over_rows, np.int64)
    np.add.at(edges, np.clip(centres - half_width, 0, rows), 1)
    np.add.at(edges, np.clip(centres + half_width, 0, rows), -1)
    return np.cumsum(edges)[:rows] > 0


def mosaic_quality(mosaic: np.ndarray, grid: WallGrid, truth: np.ndarray, truth_grid: WallGrid,
                   hand_over_rows: np.ndarray, *, seam_half_width: int = 12,
                   ripple_sigma_rows: float = 32.0, max_shift_px: int = 3,
                   block_m: float = 0.25, local_shift_px: int = 8,
                   truth_file=None) -> MosaicQuality:
    """Fidelity, seam ripple and ghosting of ``mosaic`` (on ``grid``) against the true wall.

    ``hand_over_rows`` are the rows where one frame's band ends and the next begins
    (``mosaic.json``'s ``frame_rows``); ``seam_half_width`` the rows around them that count
    as "near a seam" for ghosting.
    """
    seen = np.any(np.asarray(mosaic) > 0, axis=-1)
    margin = max(max_shift_px, local_shift_px)
    wall = truth_rows(truth, truth_grid, grid, margin, file=truth_file)
    mosaic_hp, wall_hp = high_pass(mosaic), high_pass(wall)
    local = local_fidelity(mosaic_hp, wall_hp[margin - local_shift_px:
                                              wall_hp.shape[0] - margin + local_shift_px],
                           seen, max(1, round(block_m / grid.m_per_px)), local_shift_px)
    wall, wall_hp = (x[margin - max_shift_px: x.shape[0] - margin + max_shift_px]
                     for x in (wall, wall_hp))
    fidelity, dr, dc = best_shift(mosaic_hp, wall_hp, seen, max_shift_px)
    aligned = np.roll(wall_hp[max_shift_px + dr: max_shift_px + dr + grid.rows], -dc, axis=1)
    near = seam_rows_mask(grid.rows, hand_over_rows, seam_half_width)[:, None] & seen
    away = ~near & seen
    ncc_near, ncc_away = _ncc(mosaic_hp, aligned, near), _ncc(mosaic_hp, aligned, away)
    ghosting = 1.0 - ncc_near / ncc_away if ncc_away > 0 else float("nan")
    truth_aligned = wall[max_shift_px + dr: max_shift_px + dr + grid.rows]
    profile = row_ripple(mosaic, seen, ripple_sigma_rows)
    truth_profile = row_ripple(truth_aligned, np.ones(seen.shape, bool), ripple_sigma_rows)
    truth_ripple = float(np.std(truth_profile))
    seam_ripple = unexplained_ripple(profile, truth_profile) / max(truth_ripple, 1e-12)
    return MosaicQuality(fidelity=fidelity, local_fidelity=local, seam_ripple=seam_ripple,
                         ripple=float(np.std(profile)), truth_ripple=truth_ripple,
                         ghosting=ghosting,
                         shift_rows=dr, shift_cols=dc, rows=grid.rows)


def _quality_of_run(mosaic_dir, truth: np.ndarray, truth_grid: WallGrid, truth_file,
                    overlap_px: int) -> MosaicQuality:
    from sewer_jax import io

    mosaic, grid, meta = io.read_mosaic(mosaic_dir)
    rows = meta.get("frame_rows")
    if not isinstance(rows, list) or not all(isinstance(r, int) for r in rows):
        raise InputError("expected the hand-over rows (a list of ints); unroll the run with "
                         "this version of sewer-jax", file=io.sidecar_path(
                             f"{mosaic_dir}/mosaic.png"), key="frame_rows")
    return mosaic_quality(mosaic, grid, truth, truth_grid, np.asarray(rows, np.int64),
                          seam_half_width=overlap_px, truth_file=truth_file)


def _made_with(mosaic_dir, config, inspection, poses) -> bool:
    """Whether ``mosaic_dir`` holds a mosaic of ``inspection`` made from ``poses`` with
    ``config``'s stitching settings and band (a reference made for an earlier run with other
    settings, or for another inspection in the same run folder, is made again)."""
    from sewer_jax import io
    from sewer_jax.config import config_to_dict

    poses_csv = mosaic_dir / "poses.csv"
    if not (io.mosaic_is_whole(mosaic_dir) and poses_csv.is_file()):  # a section deleted
        return False
    recorded = io.read_sidecar(mosaic_dir / "mosaic.png")
    if not (recorded.get("stitch") == config_to_dict(config)["stitch"]
            and recorded.get("inspection") == str(inspection.root.resolve())
            and all(recorded.get(key) == getattr(config.unroll, key)
                    for key in ("lookahead_m", "cols", "theta0_deg"))):
        return False
    try:
        made_from = io.read_poses_csv(poses_csv, expected_count=inspection.frame_count)
    except InputError:
        return False
    return bool(np.allclose(np.asarray(made_from.t), np.asarray(poses.t), atol=1e-9)
                and np.allclose(np.asarray(made_from.R), np.asarray(poses.R), atol=1e-9))


def evaluate_run(run_dir, inspection, config, *, progress=None, log=print
                 ) -> dict[str, MosaicQuality]:
    """Quality of the mosaic in ``run_dir`` and, for contrast, of the same inspection
    stitched with its true poses and with the axis assumption (made once, with the same
    stitching settings and band look-ahead as the run, under ``run_dir/evaluate/``).

    Returns ``{label: quality}``, the run first (labelled by its poses: ``estimated``, a
    file, ``axis``).
    """
    import dataclasses as dc
    from pathlib import Path

    from sewer_jax import io
    from sewer_jax.config import StitchConfig
    from sewer_jax.pipeline import resolve_poses, run_unroll

    run_dir = Path(run_dir)
    if inspection.truth_dir is None:
        raise InputError("not a synthetic inspection (no truth/ folder)", file=inspection.root)
    truth_file = inspection.truth_dir / "wall.json"
    truth, truth_grid, _ = io.read_mosaic(inspection.truth_dir, stem="wall")
    _, run_grid, meta = io.read_mosaic(run_dir)
    # The references share the run's columns, where they start and (below) its stitching.
    config = dc.replace(config, unroll=dc.replace(config.unroll, cols=run_grid.cols,
                                                  theta0_deg=run_grid.theta0_deg))
    recorded = meta.get("stitch")
    if isinstance(recorded, dict):  # compare like with like: the run's stitching settings
        known = {f.name for f in dc.fields(StitchConfig)}
        try:
            stitch = StitchConfig(**{k: v for k, v in recorded.items() if k in known})
        except InputError as err:
            raise InputError(err.message, file=io.sidecar_path(run_dir / "mosaic.png"),
                             key=f"stitch.{err.key}") from None
        config = dc.replace(config, stitch=stitch)
    lookahead = meta.get("lookahead_m")  # ... and the band each frame contributes, exactly
    if isinstance(lookahead, (int, float)) and not isinstance(lookahead, bool):
        try:
            config = dc.replace(config, unroll=dc.replace(
                config.unroll, lookahead_m=float(lookahead), lookahead_auto=False))
        except InputError as err:
            raise InputError(err.message, file=io.sidecar_path(run_dir / "mosaic.png"),
                             key="lookahead_m") from None
    references = (("true poses", inspection.truth_dir / "poses.csv"), ("axis", "axis"))
    label = str(meta.get("poses") or "this run")
    if label in dict(references):  # a run made with the axis keeps its own column
        label = f"this run ({label})"
    results = {label: _quality_of_run(run_dir, truth, truth_grid, truth_file,
                                      config.stitch.overlap_px)}
    for name, source in references:
        out = run_dir / "evaluate" / name.replace(" ", "-")
        poses, description = resolve_poses(inspection, source)
        if not _made_with(out, config, inspection, poses):
            log(f"stitching with {name} -> {out}")
            run_unroll(inspection, poses, out, config, poses_source=description,
                       progress=progress)
        results[name] = _quality_of_run(out, truth, truth_grid, truth_file,
                                        config.stitch.overlap_px)
    return results
