"""Files at the edges of the pipeline: inspection folders, frames, poses, images and mosaics.

Everything here turns user files into plain values (NumPy arrays, geometry dataclasses) and
back; the numerical stages never touch the disk. Malformed input raises
:class:`sewer_jax.errors.InputError` naming the file and the key; every write is atomic.
"""

from sewer_jax.io.atomic import (atomic_write_bytes, atomic_write_json, atomic_write_text,
                                 json_text, make_folder)
from sewer_jax.io.frames import FrameSource, PatternFrames, VideoFrames
from sewer_jax.io.images import (
    MosaicLayout,
    MosaicWriter,
    encode_image,
    mosaic_layout,
    mosaic_digest,
    mosaic_files,
    mosaic_is_whole,
    read_image,
    read_mosaic,
    read_sidecar,
    rows_per_section,
    sidecar_path,
    write_image,
    write_mosaic,
)
from sewer_jax.io.inspection import (
    FORMAT,
    INSPECTION_JSON,
    Inspection,
    load_inspection,
    write_inspection_json,
)
from sewer_jax.io.poses import POSES_HEADER, read_poses_csv, read_truth_sections, write_poses_csv

__all__ = [
    "FORMAT", "INSPECTION_JSON", "POSES_HEADER", "FrameSource", "Inspection", "PatternFrames",
    "VideoFrames", "atomic_write_bytes", "atomic_write_json", "atomic_write_text", "json_text",
    "make_folder", "MosaicLayout", "MosaicWriter", "mosaic_layout",
    "encode_image", "load_inspection", "mosaic_digest", "mosaic_files", "mosaic_is_whole",
    "read_image", "read_mosaic",
    "read_poses_csv", "read_sidecar", "read_truth_sections", "rows_per_section", "sidecar_path",
    "write_image", "write_inspection_json", "write_mosaic", "write_poses_csv",
]
