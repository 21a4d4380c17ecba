"""Your own footage: a video, a folder of frames, or a folder of such sequences as a source.

``data.root`` (``configs/video.py``) names one of:
  * a video file (any container OpenCV decodes: .mp4, .avi, .mov, .mkv, ...): one sequence;
  * a folder that holds frames (.png / .jpg / .jpeg, ordered by name with numbers compared as
    numbers, so ``f2.png`` comes before ``f10.png``): one sequence;
  * a folder of such folders and videos, searched recursively: every video and every folder that
    directly holds frames is one sequence, named by its path below the root.

Sequences are never bridged: a target's neighbours (``frame_ids`` x ``data.frame_stride``) come from
its own sequence, and a frame that cannot be used (unreadable, of another size) splits its sequence
in two, so no window spans it. Each sequence is decoded once, cut (``data.crop``), fitted to the
network size (``data.fit``: "crop" resizes to cover and centre-crops, "pad" resizes to fit inside and
pads with black, "stretch" resizes without keeping the aspect ratio) and kept as uint8 frames in a
cache folder (``data.cache_dir``, else ``$FMDEPTH_CACHE``, else ``~/.cache/fmdepth_jax``), keyed by
the files' names, sizes and times and by the geometry; a second run, the validation split and the
evaluation read the cache. Intrinsics follow every cut and resize (simple scaling of the pixel
grid, the convention of the KITTI sources: ``c' = s c``).

Intrinsics, first found wins (``sequence_intrinsics``): ``data.intrinsics`` ("fx,fy,cx,cy" in pixels of
the original frames, or normalised by their width and height when all four are below 4; or the path
of a file), then ``intrinsics.txt`` or ``calib.txt`` in the sequence's folder or any folder above it
up to the root (a 3x3 matrix, a 3x4 projection matrix, or KITTI lines such as ``P_rect_02: ...``,
``P0: ...`` or ``K: ...``), then ``data.fov_deg`` (the horizontal field of view, principal point at
the centre: a guess, and a warning says so).

Targets are dropped, and counted in the start-up report, when a neighbour falls outside the
sequence, when the camera is static (the mean absolute grey-level difference to a temporal neighbour
is below ``data.static_threshold``: depth cannot be learnt from a camera that does not move, and
duplicated frames teach the network that every pixel is at infinity), or when the stereo partner of
a stereo config is missing. The last ``data.val_fraction`` of each sequence's frames (or the whole
sequences named in ``data.val_sequences``) is the validation and test split; no training window
reaches into it.
"""

from fmdepth_jax.data.video.frames import (
    IMAGE_EXTENSIONS,
    VIDEO_EXTENSIONS,
    PreparedSequence,
    SequenceInput,
    default_cache_dir,
    find_sequences,
    natural_key,
    open_frames,
    prepare_sequence,
    read_frames,
    sequence_cache_key,
)
from fmdepth_jax.data.video.geometry import (
    FITS,
    FrameGeometry,
    apply_geometry,
    plan_geometry,
    restore_geometry,
    transform_intrinsics,
)
from fmdepth_jax.data.video.intrinsics import (
    INTRINSICS_FILES,
    check_intrinsics,
    find_intrinsics_file,
    intrinsics_matrix,
    read_intrinsics_file,
    sequence_intrinsics,
)
from fmdepth_jax.data.video.selection import frame_differences, split_targets, window_length
from fmdepth_jax.data.video.source import (
    NoHeldOutTargets,
    VideoSource,
    find_ground_truth,
    format_report,
    make_video_source,
    read_ground_truth,
)

__all__ = [
    "VIDEO_EXTENSIONS",
    "IMAGE_EXTENSIONS",
    "INTRINSICS_FILES",
    "FITS",
    "SequenceInput",
    "natural_key",
    "find_sequences",
    "read_frames",
    "FrameGeometry",
    "plan_geometry",
    "apply_geometry",
    "restore_geometry",
    "transform_intrinsics",
    "intrinsics_matrix",
    "read_intrinsics_file",
    "find_intrinsics_file",
    "sequence_intrinsics",
    "check_intrinsics",
    "PreparedSequence",
    "default_cache_dir",
    "sequence_cache_key",
    "prepare_sequence",
    "open_frames",
    "frame_differences",
    "window_length",
    "split_targets",
    "VideoSource",
    "find_ground_truth",
    "read_ground_truth",
    "NoHeldOutTargets",
    "make_video_source",
    "format_report",
]
