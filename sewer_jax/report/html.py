"""``report.html``: one self-contained file an engineer opens in any browser (SPEC §4).

Everything is embedded as ``data:`` URIs (no external link, no network, no script library):

- **Summary**: pipe, inspected length, frames, processing time, model, per-class counts.
- **Camera path**: ``path.png`` (estimated path against the axis assumption), when there is one.
- **Mosaic viewer**: the mosaic shrunk by a whole factor to about ``report.mosaic_cols``
  columns and cut into JPEG tiles of ``report.tile_rows`` rows (a 100 m DN300 pipe is ~42,000
  displayed rows; tiles keep decoding lazy and the file small), distance running down, clock
  positions across (12 at the left edge for ``theta0_deg = 0``, 6 in the middle). Over each
  tile lies an RGBA PNG of the labels in the SPEC §5 colours, block-reduced with a per-block
  *maximum* class so a 1-px crack survives the shrinking; a checkbox and a slider (plain
  inline JavaScript) toggle it and set its opacity. A distance ruler scrolls with the mosaic;
  every observation has a numbered box.
- **Observations** sorted by distance, each with a thumbnail cut from the full-resolution
  mosaic (object outlined in its class colour) and a link that scrolls the viewer to it.
"""

from __future__ import annotations

import base64
import html
import math
from collections import Counter
from os import PathLike
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import cv2
import numpy as np

from sewer_jax.config import Config, ReportConfig
from sewer_jax.geometry import WallGrid
from sewer_jax.io import atomic_write_text, encode_image
from sewer_jax.io._common import read_bytes
from sewer_jax.report.observations import NOT_ANNOTATED, Observation, report_config
from sewer_jax.synth.wall.spec import CLASS_COLOURS, CLASS_NAMES

REPORT_NAME = "report.html"
#: Clock hours labelled above the viewer.
_CLOCK_MARKS = (12, 3, 6, 9)
#: Width of the distance ruler beside the viewer (the CSS of #ruler says the same).
_RULER_PX = 60


# ---------------------------------------------------------------------- images
def _data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def _jpeg_uri(rgb: np.ndarray, quality: int) -> str:
    return _data_uri(encode_image(np.ascontiguousarray(rgb), ".jpg", quality=quality),
                     "image/jpeg")


def _rgba_png_uri(rgba: np.ndarray) -> str:
    """PNG with transparency (``encode_image`` writes RGB and grey only)."""
    ok, buffer = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgba),
                                                   cv2.COLOR_RGBA2BGRA))
    if not ok:  # pragma: no cover - uint8 RGBA always encodes
        raise ValueError("OpenCV could not encode the overlay")
    return _data_uri(buffer.tobytes(), "image/png")


def shrink_factor(cols: int, target_cols: int) -> int:
    """Whole factor that brings ``cols`` closest to ``target_cols`` (at least 1)."""
    return max(1, round(cols / target_cols))


def _pad_rows(array: np.ndarray, factor: int, value: int | None) -> np.ndarray:
    extra = -array.shape[0] % factor
    if not extra:
        return array
    pad = [(0, extra)] + [(0, 0)] * (array.ndim - 1)
    if value is None:
        return np.pad(array, pad, mode="edge")
    return np.pad(array, pad, constant_values=value)


def shrink_mosaic(rgb: np.ndarray, factor: int) -> np.ndarray:
    """Block mean over ``factor × factor`` pixels (the last rows are edge-padded)."""
    if factor == 1:
        return rgb
    rgb = _pad_rows(rgb, factor, None)
    rows, cols = rgb.shape[0] // factor, rgb.shape[1] // factor
    return cv2.resize(rgb[:, :cols * factor], (cols, rows), interpolation=cv2.INTER_AREA)


def shrink_labels(labels: np.ndarray, factor: int) -> np.ndarray:
    """Block maximum of the class index (255 counts as background), so thin objects survive."""
    labels = np.where(labels == NOT_ANNOTATED, 0, labels).astype(np.uint8)
    if factor == 1:
        return labels
    labels = _pad_rows(labels, factor, 0)
    rows, cols = labels.shape[0] // factor, labels.shape[1] // factor
    blocks = labels[:, :cols * factor].reshape(rows, factor, cols, factor)
    return blocks.max(axis=(1, 3))


def label_overlay(labels: np.ndarray) -> np.ndarray:
    """RGBA: SPEC §5 colour where there is an object, transparent elsewhere."""
    rgba = np.zeros((*labels.shape, 4), np.uint8)
    known = labels < len(CLASS_NAMES)
    rgba[..., :3][known] = CLASS_COLOURS[labels[known]]
    rgba[..., 3] = np.where(known & (labels > 0), 255, 0)
    return rgba


def _tiles(mosaic: np.ndarray, labels: np.ndarray, factor: int, tile_rows: int,
           quality: int) -> Iterator[tuple[int, int, str, str]]:
    """``(displayed top row, displayed rows, wall JPEG uri, overlay PNG uri)`` per tile."""
    source_rows = tile_rows * factor
    for top in range(0, mosaic.shape[0], source_rows):
        wall = shrink_mosaic(mosaic[top:top + source_rows], factor)
        overlay = label_overlay(shrink_labels(labels[top:top + source_rows], factor))
        yield top // factor, wall.shape[0], _jpeg_uri(wall, quality), _rgba_png_uri(overlay)


def thumbnail(mosaic: np.ndarray, labels: np.ndarray, obs: Observation, grid: WallGrid,
              cfg: ReportConfig) -> np.ndarray:
    """The wall around ``obs`` (columns wrapped), its outline drawn, longer side = thumbnail_px.

    The window is widened so neither side is under a third of the other, which keeps a ring
    (a joint) or a long deposit recognisable.
    """
    margin = int(round(cfg.thumbnail_margin_m / grid.m_per_px))
    rows = obs.row_end - obs.row_start + 1 + 2 * margin
    cols = min(grid.cols, obs.col_span + 2 * margin)
    rows, cols = max(rows, cols // 3), max(cols, min(grid.cols, rows // 3))
    centre_row = (obs.row_start + obs.row_end) // 2
    top = int(np.clip(centre_row - rows // 2, 0, max(0, grid.rows - rows)))
    row_index = np.arange(top, min(grid.rows, top + rows))
    left = obs.col_start + obs.col_span // 2 - cols // 2
    col_index = np.arange(left, left + cols) % grid.cols
    crop = np.ascontiguousarray(mosaic[np.ix_(row_index, col_index)])
    # The class's pixels within the object's own box: not its neighbours of the same class.
    in_rows = (row_index >= obs.row_start) & (row_index <= obs.row_end)
    in_cols = (col_index - obs.col_start) % grid.cols < obs.col_span
    mask = (labels[np.ix_(row_index, col_index)] == CLASS_NAMES.index(obs.class_name)) \
        & in_rows[:, None] & in_cols[None, :]
    scale = cfg.thumbnail_px / max(crop.shape[:2])
    size = (max(1, round(crop.shape[1] * scale)), max(1, round(crop.shape[0] * scale)))
    small = cv2.resize(crop, size, interpolation=cv2.INTER_AREA)
    # Area-weighted, then any coverage: a 1-px crack shrunk tenfold still gets its outline.
    small_mask = (cv2.resize(mask.astype(np.float32), size, interpolation=cv2.INTER_AREA)
                  > 0).astype(np.uint8)
    contours, _ = cv2.findContours(small_mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    colour = tuple(int(c) for c in CLASS_COLOURS[CLASS_NAMES.index(obs.class_name)])
    cv2.drawContours(small, contours, -1, colour, 1)
    return small


# ---------------------------------------------------------------------- HTML pieces
_CSS = """
body{font-family:system-ui,sans-serif;margin:1.5em;color:#222;background:#fafafa}
h1{margin-bottom:.2em} h2{margin-top:1.6em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;font-size:.9em} td,th{border:1px solid #ccc;padding:.25em .5em}
th{background:#eee;text-align:left} td.num{text-align:right;font-variant-numeric:tabular-nums}
.swatch{display:inline-block;width:1em;height:1em;border:1px solid #444;vertical-align:middle}
#layout{display:flex;gap:1.5em;align-items:flex-start;flex-wrap:wrap}
#viewer{height:min(80vh,900px);overflow-y:auto;border:1px solid #888;background:#111;position:relative}
#viewer-inner{display:flex}
#ruler{position:relative;width:60px;margin-top:18px;color:#ddd;font-size:.75em}
.tick{position:absolute;right:.3em;border-top:1px solid #aaa;width:100%;text-align:right}
#strip{position:relative}
.tile{position:absolute;left:0}
.tile img{position:absolute;left:0;top:0;display:block}
.labels{opacity:.6}
#viewer.no-overlay .labels{display:none}
.marker{position:absolute;outline:1px solid #fff;outline-offset:2px;color:#fff;
  font-size:.7em;text-decoration:none;min-width:2px;min-height:2px}
.marker.current{outline:2px solid #ff0}
#clock{position:sticky;top:0;z-index:2;height:18px;background:#333;color:#fff;font-size:.8em}
#clock span{position:absolute;transform:translateX(-50%)}
tr.current{background:#ffd}
img.thumb{display:block}
"""

_SCRIPT = r"""
(function(){
  var viewer=document.getElementById('viewer');
  document.getElementById('overlay-toggle').addEventListener('change',function(e){
    viewer.classList.toggle('no-overlay',!e.target.checked);});
  var opacity=document.getElementById('overlay-opacity');
  function setOpacity(){var v=opacity.value/100;
    document.querySelectorAll('img.labels').forEach(function(i){i.style.opacity=v;});}
  opacity.addEventListener('input',setOpacity);setOpacity();
  function show(id){
    document.querySelectorAll('.current').forEach(function(e){e.classList.remove('current');});
    var boxes=document.querySelectorAll('.marker[data-obs="'+id+'"]');
    boxes.forEach(function(b){b.classList.add('current');});
    var row=document.getElementById('obs-'+id); if(row){row.classList.add('current');}
    if(boxes.length){viewer.scrollTop=Math.max(0,boxes[0].offsetTop-viewer.clientHeight/3);}
  }
  document.querySelectorAll('a.goto').forEach(function(a){a.addEventListener('click',
    function(e){e.preventDefault();show(a.dataset.obs);});});
  document.querySelectorAll('.marker').forEach(function(m){m.addEventListener('click',
    function(e){e.preventDefault();show(m.dataset.obs);
      var row=document.getElementById('obs-'+m.dataset.obs);
      if(row){row.scrollIntoView({block:'center'});}});});
  // report.html?obs=12 opens the viewer at observation 12 (a link an engineer can share).
  var wanted=/[?&]obs=(\d+)/.exec(location.search); if(wanted){show(wanted[1]);}
  document.body.setAttribute('data-ready','1');
})();
"""


def _esc(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _fixed(value: float, decimals: int = 2) -> str:
    """``value`` with ``decimals`` decimals, never ``-0.00`` for one that rounds to zero (the
    first row's outer edge lies half a pixel before 0 m)."""
    return f"{round(value, decimals) + 0.0:.{decimals}f}"


def _metres(z: float, decimals: int = 2) -> str:
    return f"{_fixed(z, decimals)} m"


def _key_value_table(items: Mapping[str, Any]) -> str:
    rows = "".join(f"<tr><th>{_esc(k)}</th><td>{_esc(v)}</td></tr>" for k, v in items.items())
    return f"<table>{rows}</table>"


def _swatch(class_name: str) -> str:
    r, g, b = (int(c) for c in CLASS_COLOURS[CLASS_NAMES.index(class_name)])
    return f'<span class="swatch" style="background:rgb({r},{g},{b})"></span>'


def _class_counts(observations: Sequence[Observation]) -> str:
    counts = Counter(o.class_name for o in observations)
    continuous = Counter(o.class_name for o in observations if o.continuous)
    length = Counter()
    for o in observations:
        length[o.class_name] += o.length_m
    rows = "".join(
        f"<tr><td>{_swatch(name)} {_esc(name)}</td><td class=num>{counts[name]}</td>"
        f"<td class=num>{continuous[name]}</td><td class=num>{length[name]:.2f}</td></tr>"
        for name in CLASS_NAMES[1:])
    return ("<table><tr><th>class</th><th>objects</th><th>continuous</th>"
            f"<th>length along the pipe (m)</th></tr>{rows}</table>")


def _ruler(grid: WallGrid, factor: int, displayed_rows: int) -> str:
    """Distance ticks every 0.1/0.2/0.5/1/2/5… m, at least ~60 displayed px apart."""
    m_per_display_px = grid.m_per_px * factor
    step = next(s for s in (m * 10.0 ** e for e in range(-1, 4) for m in (1, 2, 5))
                if s / m_per_display_px >= 60)
    z0 = float(grid.z0_m) - grid.m_per_px / 2  # top edge of the first row
    first = math.ceil(z0 / step) * step
    ticks = []
    z = first
    while (top := (z - z0) / m_per_display_px) < displayed_rows:
        ticks.append(f'<div class="tick" style="top:{top:.1f}px">{_metres(z, 1)}</div>')
        z += step
    return f'<div id="ruler" style="height:{displayed_rows}px">{"".join(ticks)}</div>'


def _clock_labels(grid: WallGrid, width: int) -> str:
    spans = []
    for hour in _CLOCK_MARKS:
        left = ((hour % 12) * 30.0 - grid.theta0_deg) % 360.0 / 360.0 * width
        spans.append(f'<span style="left:{left:.1f}px">{hour}</span>')
    return f'<div id="clock" style="width:{width}px">{"".join(spans)}</div>'


def _markers(observations: Sequence[Observation], grid: WallGrid, factor: int) -> str:
    """Boxes over the viewer; an object across the seam gets one box on each side."""
    boxes = []
    for o in observations:
        top = o.row_start / factor
        height = (o.row_end - o.row_start + 1) / factor
        parts = [(o.col_start, min(o.col_span, grid.cols - o.col_start))]
        if o.col_start + o.col_span > grid.cols:
            parts.append((0, o.col_start + o.col_span - grid.cols))
        for col, span in parts:
            boxes.append(
                f'<a class="marker" href="#obs-{o.id}" data-obs="{o.id}" '
                f'title="{o.id}: {_esc(o.class_name)} {_metres(o.z_start_m)}" '
                f'style="top:{top:.1f}px;left:{col / factor:.1f}px;'
                f'width:{span / factor:.1f}px;height:{height:.1f}px">{o.id}</a>')
    return "".join(boxes)


def _viewer(mosaic: np.ndarray, labels: np.ndarray, grid: WallGrid,
            observations: Sequence[Observation], cfg: ReportConfig) -> str:
    factor = shrink_factor(grid.cols, cfg.mosaic_cols)
    width = grid.cols // factor
    tiles, displayed = [], 0
    for top, rows, wall_uri, overlay_uri in _tiles(mosaic, labels, factor, cfg.tile_rows,
                                                   cfg.jpeg_quality):
        tiles.append(f'<div class="tile" style="top:{top}px;width:{width}px;height:{rows}px">'
                     f'<img class="wall" loading="lazy" alt="mosaic from row {top * factor}" '
                     f'width="{width}" height="{rows}" src="{wall_uri}">'
                     f'<img class="labels" loading="lazy" alt="labels" width="{width}" '
                     f'height="{rows}" src="{overlay_uri}"></div>')
        displayed = top + rows
    controls = ('<p><label><input type="checkbox" id="overlay-toggle" checked> labels overlay'
                '</label> &nbsp; opacity <input type="range" id="overlay-opacity" min="0" '
                'max="100" value="60"> &nbsp; <span>1 displayed px = '
                f'{grid.mm_per_px * factor:.2f} mm</span></p>')
    return (f'{controls}<div id="viewer" style="width:{width + _RULER_PX + 18}px">'
            f'<div id="viewer-inner">{_ruler(grid, factor, displayed)}<div>'
            f'{_clock_labels(grid, width)}'
            f'<div id="strip" style="width:{width}px;height:{displayed}px">{"".join(tiles)}'
            f'{_markers(observations, grid, factor)}</div></div></div></div>')


def _observation_table(mosaic: np.ndarray, labels: np.ndarray, grid: WallGrid,
                       observations: Sequence[Observation], cfg: ReportConfig) -> str:
    header = ("<tr><th>id</th><th>view</th><th>class</th><th>EN 13508-2</th><th>PACP</th>"
              "<th>from (m)</th><th>to (m)</th><th>length (m)</th><th>clock</th>"
              "<th>area (cm²)</th><th>continuous</th><th>at joint</th><th>confidence</th>"
              "<th>description</th></tr>")
    rows = []
    for o in sorted(observations, key=lambda o: (o.z_start_m, o.id)):
        thumb = _jpeg_uri(thumbnail(mosaic, labels, o, grid, cfg), cfg.jpeg_quality)
        confidence = "" if o.confidence is None else f"{o.confidence:.2f}"
        rows.append(
            f'<tr id="obs-{o.id}"><td class=num><a class="goto" href="#viewer" '
            f'data-obs="{o.id}">{o.id}</a></td>'
            f'<td><img class="thumb" loading="lazy" alt="observation {o.id}" src="{thumb}">'
            f'</td><td>{_swatch(o.class_name)} {_esc(o.class_name)}</td>'
            f'<td>{_esc(o.code_en13508)}</td><td>{_esc(o.code_pacp)}</td>'
            f'<td class=num>{_fixed(o.z_start_m)}</td><td class=num>{_fixed(o.z_end_m)}</td>'
            f'<td class=num>{_fixed(o.length_m)}</td>'
            f'<td class=num>{o.clock_from} → {o.clock_to}</td>'
            f'<td class=num>{o.area_cm2:.1f}</td><td>{"yes" if o.continuous else ""}</td>'
            f'<td>{"yes" if o.at_joint else ""}</td><td class=num>{confidence}</td>'
            f'<td>{_esc(o.description)}</td></tr>')
    if not rows:
        return "<p>No observations.</p>"
    return f"<table id=\"observations\">{header}{''.join(rows)}</table>"


def _unsure_item(unsure: Sequence[Observation], cfg: ReportConfig) -> dict[str, str]:
    """The summary row naming the defects not listed for their confidence (none: no row)."""
    if not unsure:
        return {}
    named = ", ".join(f"{o.class_name} at {_metres(o.z_start_m)} ({o.confidence:.2f})"
                      for o in unsure)
    return {f"not listed (confidence < {cfg.min_confidence:g})": named}


def _timing_items(timings: Mapping[str, float] | None) -> dict[str, str]:
    if not timings:
        return {}
    items = {f"time: {name}": f"{seconds:.1f} s" for name, seconds in timings.items()}
    items["processing time"] = f"{sum(timings.values()):.1f} s"
    return items


def render_report(*, inspection_summary: Mapping[str, Any], mosaic_rgb: np.ndarray,
                  labels: np.ndarray, grid: WallGrid, observations: Sequence[Observation],
                  path_png: bytes | None = None, timings: Mapping[str, float] | None = None,
                  model_info: Mapping[str, Any] | None = None,
                  config: Config | ReportConfig | None = None,
                  unsure: Sequence[Observation] = ()) -> str:
    """The report as one HTML string (see the module doc); ``unsure``: the defects left out
    for their confidence, named in one summary row so that nothing vanishes unsaid."""
    cfg = report_config(config)
    mosaic_rgb, labels = np.asarray(mosaic_rgb), np.asarray(labels)
    for name, array in (("mosaic_rgb", mosaic_rgb), ("labels", labels)):
        if array.shape[:2] != (grid.rows, grid.cols):
            raise ValueError(f"{name} of shape {array.shape} does not match the grid "
                             f"({grid.rows} x {grid.cols})")
    if mosaic_rgb.ndim == 2:
        mosaic_rgb = np.repeat(mosaic_rgb[..., None], 3, axis=2)
    z_first = float(grid.z0_m) - grid.m_per_px / 2
    summary = {**{str(k): v for k, v in inspection_summary.items()},
               "mosaic": f"{grid.rows} x {grid.cols} px, {grid.mm_per_px:.3f} mm/px, "
                         f"{_metres(z_first)} to {_metres(z_first + grid.rows * grid.m_per_px)}",
               "observations": len(observations), **_unsure_item(unsure, cfg),
               **_timing_items(timings)}
    model = _key_value_table(model_info) if model_info else "<p>Not recorded.</p>"
    path = (f'<img alt="camera path" src="{_data_uri(path_png, "image/png")}" '
            'style="max-width:100%">' if path_png else
            "<p>No camera path plot (poses were not estimated for this run).</p>")
    title = _esc(inspection_summary.get("pipe", "sewer inspection"))
    return (
        f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f'<title>Inspection report: {title}</title><style>{_CSS}</style></head>'
        f'<body data-ready="0"><h1>Inspection report</h1>'
        f'<div id="layout"><div><h2>Summary</h2>{_key_value_table(summary)}'
        f'<h2>Model</h2>{model}<h2>Observations per class</h2>{_class_counts(observations)}'
        f'<h2>Camera path</h2>{path}</div>'
        f'<div><h2>Mosaic</h2>{_viewer(mosaic_rgb, labels, grid, observations, cfg)}</div>'
        f'</div><h2>Observations (by distance)</h2>'
        f'{_observation_table(mosaic_rgb, labels, grid, observations, cfg)}'
        f'<p><small>Codes are a proposal from the segmentation and the wall geometry '
        f'(sewer_jax.report.codes); an inspection engineer checks them.</small></p>'
        f'<script>{_SCRIPT}</script></body></html>\n')


def write_report(out_dir: str | PathLike, *, inspection_summary: Mapping[str, Any],
                 mosaic_rgb: np.ndarray, labels: np.ndarray, grid: WallGrid,
                 observations: Sequence[Observation], path_png: str | PathLike | None = None,
                 timings: Mapping[str, float] | None = None,
                 model_info: Mapping[str, Any] | None = None,
                 config: Config | ReportConfig | None = None,
                 unsure: Sequence[Observation] = ()) -> Path:
    """Write ``out_dir/report.html`` (atomically) and return its path.

    ``inspection_summary``: key → value rows shown first (e.g. pipe, length, frames);
    ``timings``: stage → seconds (their sum is the processing time); ``model_info``: key →
    value rows about the segmentation model; ``path_png``: the camera path plot, embedded;
    ``unsure``: the defects left out for their confidence.
    """
    path_bytes = None if path_png is None else read_bytes(Path(path_png))
    text = render_report(inspection_summary=inspection_summary, mosaic_rgb=mosaic_rgb,
                         labels=labels, grid=grid, observations=observations,
                         path_png=path_bytes, timings=timings, model_info=model_info,
                         config=config, unsure=unsure)
    return atomic_write_text(Path(out_dir) / REPORT_NAME, text)
