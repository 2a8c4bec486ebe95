"""Limits on input motions: what `render`, `edit`, `export` and the web demo accept.

A motion file is read whole into memory and every later step (forward kinematics, rendering,
the edit's candidate search) costs time and memory in proportion to its frames, so an input
far longer than any clip the model deals with would hold the machine (or the demo's queue) for
minutes. The limits are far beyond a real clip (HumanML3D's longest is 10 s; a mocap take a
few minutes) and are checked from the file's size and header, before anything
is allocated:

- MAX_MOTION_SECONDS: 5 minutes of motion (6000 frames at t2m's 20 fps).
- MAX_MOTION_FILE_MB: 64 MiB on disk (a float64 features `.npy` of 6000 frames is 12.6 MB; a
  5-minute BVH at 120 fps about 30 MB).
- BVH frame time between 1/1000 s and 1 s per frame (1000 to 1 fps).
- MAX_POSITION_M: every joint within 10 km of the origin, a bound no recorded or generated
  motion reaches (values like 1e30 come from a wrong unit or damaged data and would be
  written into a BVH as nonsense).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "MAX_MOTION_SECONDS",
    "MAX_MOTION_FILE_MB",
    "MAX_POSITION_M",
    "MIN_FRAME_TIME_S",
    "MAX_FRAME_TIME_S",
    "max_frames",
    "check_file_size",
    "check_frames",
    "check_positions",
]

MAX_MOTION_SECONDS = 300.0
MAX_MOTION_FILE_MB = 64
MAX_POSITION_M = 1.0e4
MIN_FRAME_TIME_S = 1.0e-3
MAX_FRAME_TIME_S = 1.0


def max_frames(fps: float = 20.0) -> int:
    """Frames in MAX_MOTION_SECONDS at `fps` (6000 at 20 fps)."""
    return int(MAX_MOTION_SECONDS * fps)


def check_file_size(path, error=ValueError, max_mb: float = MAX_MOTION_FILE_MB) -> int:
    """The size of `path` in bytes; `error` naming the file and the limit when it is larger."""
    import os

    size = os.path.getsize(path)
    if size > max_mb * 2**20:
        raise error(
            f"{path}: {size / 2**20:.1f} MiB; motion files are limited to {max_mb:g} MiB "
            f"({MAX_MOTION_SECONDS / 60:g} minutes of motion is far less)"
        )
    return size


def check_frames(frames: int, name, error=ValueError, fps: float = 20.0) -> None:
    """`error` naming `name` when `frames` exceed MAX_MOTION_SECONDS at `fps`."""
    limit = max_frames(fps)
    if frames > limit:
        raise error(
            f"{name}: {frames} frames ({frames / fps:.0f} s at {fps:g} fps); motions are "
            f"limited to {limit} frames ({MAX_MOTION_SECONDS:g} s)"
        )


def check_positions(joints: np.ndarray, name, error=ValueError) -> None:
    """`error` naming `name`, the frame and the value when joints (T, J, 3) in metres hold NaN,
    Inf or a coordinate beyond MAX_POSITION_M."""
    joints = np.asarray(joints)
    finite = np.isfinite(joints)
    if not finite.all():
        frame = int(np.argwhere(~finite)[0][0])
        raise error(
            f"{name}: NaN or infinite joint positions (first at frame {frame}); expected "
            "finite values"
        )
    far = np.abs(joints) > MAX_POSITION_M
    if far.any():
        frame, joint, axis = (int(i) for i in np.argwhere(far)[0])
        raise error(
            f"{name}: joint {joint} at frame {frame} is {float(joints[frame, joint, axis]):.3g} m "
            f"along {'xyz'[axis]}; positions are limited to +-{MAX_POSITION_M:g} m (a "
            "wrong unit, or damaged or un-normalised data?)"
        )
