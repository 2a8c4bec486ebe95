"""Looking at motion: joints (T, J, 3) -> a 3-D stick-figure GIF or MP4, frames, or a PNG sheet.

What a viewer sees, and why:

- Left limbs blue, right limbs orange, spine and head dark grey (the Okabe-Ito pair, which stays
  distinct for colour-blind viewers); a small legend says which is which. "Left" is the
  skeleton's own definition, `face_joints` and `foot_joints_left/right` (the indices the features
  are built from), not the joint names, which are informative only for KIT.
- The data is Y up and right-handed, and the camera (`fastrender.Camera`) is a rotation of it,
  never a mirror image: a body facing +Z with its left at +X shows its left on the viewer's
  right when seen from the front. `elev` / `azim` keep matplotlib's meaning on the axes
  (x, -z, y) (matplotlib's vertical axis is z), the convention the earlier matplotlib figure
  used, so the default view is unchanged.
- The camera, the bounds (equal aspect, from the whole clip) and the ground are fixed for the
  clip, so the figure never jumps. The ground is the plane y = 0 with a 0.5 m grid; the root's
  path is drawn on it, the part already walked in a darker line.
- Positions are converted to metres with `skeleton.unit_scale` first (KIT is in millimetre-ish
  units), so the grid and the camera mean the same for every skeleton.

Speed: the scene is projected and drawn in 2-D with Pillow (`dcmotion.io.fastrender`, which
says how); the static parts are drawn once per clip. 196 frames at 480 x 480 take about 0.3 s
to a finished GIF on one core, about a tenth of a matplotlib 3-D figure's time
(docs/performance.md). Frames stream into the MP4 writer; a GIF holds one byte a pixel.

Writing goes through `dcmotion.io.files.atomic_path`: an interrupted or failed render leaves no
file, and an earlier file of the same name intact.
"""

from __future__ import annotations

import os
import textwrap
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from dcmotion.io.files import MotionFileError, atomic_path, load_npy
from dcmotion.motion.errors import MotionShapeError
from dcmotion.motion.layout import feature_layout
from dcmotion.motion.skeleton import SKELETONS, Skeleton, get_skeleton

__all__ = [
    "LEFT_COLOR",
    "RIGHT_COLOR",
    "CENTER_COLOR",
    "VIDEO_SUFFIXES",
    "render_frames",
    "render_motion",
    "save_contact_sheet",
    "chain_sides",
    "infer_skeleton",
    "load_joints",
]

#: Bone colours as RGB in 0..255 (Okabe-Ito blue, vermillion, near-black).
LEFT_COLOR = (0, 114, 178)
RIGHT_COLOR = (213, 94, 0)
CENTER_COLOR = (51, 51, 51)

#: Output formats `render_motion` chooses from the file's suffix.
VIDEO_SUFFIXES = (".gif", ".mp4")

_DPI = 100  # the contact sheet's header (matplotlib text)


def _hex(rgb: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


def chain_sides(skeleton: str | Skeleton) -> list[str]:
    """`"left"`, `"right"` or `"center"` for each of the skeleton's kinematic chains.

    A chain is left if it holds the left hip or shoulder of `face_joints` or a left foot joint,
    right likewise, and centre otherwise (the spine).
    """
    skel = get_skeleton(skeleton)
    r_hip, l_hip, r_shoulder, l_shoulder = skel.face_joints
    left = {l_hip, l_shoulder, *skel.foot_joints_left}
    right = {r_hip, r_shoulder, *skel.foot_joints_right}
    sides = []
    for chain in skel.kinematic_chains:
        body = set(chain[1:])  # the attachment joint belongs to the parent chain
        sides.append("left" if body & left else "right" if body & right else "center")
    return sides


# --- input ---------------------------------------------------------------------------------------
def _check_joints(joints: np.ndarray, skel: Skeleton, min_frames: int) -> np.ndarray:
    joints = np.asarray(joints)
    if joints.ndim != 3 or joints.shape[1:] != (skel.num_joints, 3):
        raise MotionShapeError(
            f"joints: expected shape (T, {skel.num_joints}, 3) for skeleton {skel.name!r}, "
            f"got {joints.shape}"
        )
    if joints.shape[0] < min_frames:
        raise MotionShapeError(
            f"joints: motion has {joints.shape[0]} frame(s), at least {min_frames} needed to render"
        )
    if not np.isfinite(joints).all():
        first = tuple(int(i) for i in np.argwhere(~np.isfinite(joints))[0])
        raise MotionShapeError(f"joints: contains NaN or Inf (first at index {first})")
    return joints.astype(np.float64)


def _check_fps(fps: float | None, skel: Skeleton) -> float:
    fps = skel.fps if fps is None else float(fps)
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps}")
    return fps


def infer_skeleton(shape: tuple[int, ...]) -> Skeleton | None:
    """The skeleton whose features (T, F) or joints (T, J, 3) have this shape, or None."""
    for skel in SKELETONS.values():
        if len(shape) == 2 and shape[1] == feature_layout(skel).dim:
            return skel
        if len(shape) == 3 and shape[1:] == (skel.num_joints, 3):
            return skel
    return None


def _expected_shapes(skel: Skeleton) -> str:
    return f"(T, {feature_layout(skel).dim}) features or (T, {skel.num_joints}, 3) joints"


def load_joints(
    path: str | os.PathLike,
    skeleton: str | Skeleton | None = None,
    *,
    mean: str | os.PathLike | None = None,
    std: str | os.PathLike | None = None,
    min_frames: int = 2,
    limits: bool = True,
) -> tuple[np.ndarray, Skeleton]:
    """Read a motion `.npy` holding features (T, F) or joints (T, J, 3), as joints.

    Args:
        path: the file.
        skeleton: `"t2m"`, `"kit"` or None to infer it from the shape.
        mean, std: `Mean.npy` / `Std.npy` (F,); when given, the features are normalised and are
            de-normalised (`Normalizer.denormalize`) before `features_to_joints`.
        min_frames: fewer frames than this is an error.
        limits: refuse files beyond `dcmotion.io.limits` (5 minutes of motion, 64 MiB, joints
            within 10 km), checked from the header before the data is read.
    Returns:
        (joints (T, J, 3) in the skeleton's units, float32; the skeleton).
    Raises:
        MotionFileError naming the file, the value found and what was expected.
    """
    from dcmotion.io import limits as lim

    path = Path(path)
    if limits:
        array = load_npy(path, max_frames=lim.max_frames(), max_mb=lim.MAX_MOTION_FILE_MB)
    else:
        array = load_npy(path)
    inferred = infer_skeleton(array.shape)
    if skeleton is None:
        if inferred is None:
            expected = " or ".join(
                _expected_shapes(get_skeleton(name)) + f" ({name})" for name in ("t2m", "kit")
            )
            raise MotionFileError(
                f"{path}: shape {array.shape} is not a motion; expected {expected}"
            )
        skel = inferred
    else:
        skel = get_skeleton(skeleton)
        if inferred is not skel:
            what = f"a {inferred.name!r} motion" if inferred is not None else "not a motion"
            raise MotionFileError(
                f"{path}: shape {array.shape} is {what}, but skeleton {skel.name!r} was asked "
                f"for, which expects {_expected_shapes(skel)}"
            )
    is_features = array.ndim == 2
    if array.shape[0] < min_frames:
        raise MotionFileError(
            f"{path}: {array.shape[0]} frame(s) (shape {array.shape}); at least {min_frames} "
            "are needed"
        )
    if not np.isfinite(array).all():
        first = tuple(int(i) for i in np.argwhere(~np.isfinite(array))[0])
        raise MotionFileError(
            f"{path}: contains NaN or Inf (first at index {first}, frame {first[0]}); expected "
            "finite values"
        )
    if mean is not None or std is not None:
        if mean is None or std is None:
            raise MotionFileError(f"{path}: de-normalising needs both a mean and a std file")
        if not is_features:
            raise MotionFileError(
                f"{path}: holds joints {array.shape}; a mean/std only applies to features"
            )
        dim = feature_layout(skel).dim
        stats = {}
        for name, stat_path in (("mean", mean), ("std", std)):
            stat = load_npy(stat_path)
            if stat.shape != (dim,):
                raise MotionFileError(
                    f"{stat_path}: {name} of shape {stat.shape}, expected ({dim},) for skeleton "
                    f"{skel.name!r}"
                )
            if not np.isfinite(stat).all():
                raise MotionFileError(f"{stat_path}: {name} contains NaN or Inf")
            if name == "std" and (stat < 0).any():
                raise MotionFileError(f"{stat_path}: std has negative values, expected >= 0")
            stats[name] = stat
        from dcmotion.motion.normalizer import Normalizer

        array = Normalizer(stats["mean"], stats["std"], skeleton=skel.name).denormalize(
            array.astype(np.float32)
        )
    if is_features:
        from dcmotion.motion.features import features_to_joints  # imports torch

        joints = features_to_joints(np.asarray(array, dtype=np.float32), skel)
    else:
        joints = np.asarray(array, dtype=np.float32)
    if limits:
        lim.check_frames(len(joints), path, MotionFileError, skel.fps)
        lim.check_positions(joints * skel.unit_scale, path, MotionFileError)
    return joints, skel


# --- the scene -----------------------------------------------------------------------------------
def _bounds(joints_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fixed (lo, hi) per data axis in metres for the whole clip, with a margin and a floor.

    Margins scale with the figure's height, so a 1-unit-tall KIT body and a 1.7 m t2m body
    are framed alike.
    """
    lo = joints_m.reshape(-1, 3).min(0)
    hi = joints_m.reshape(-1, 3).max(0)
    lo[1] = min(lo[1], 0.0)  # the ground is always in view
    height = max(hi[1] - lo[1], 0.2)
    margin = 0.15 * height
    lo[[0, 2]] -= margin
    hi[[0, 2]] += margin
    hi[1] += 0.05 * height
    # a figure standing still should not stand on a sliver: at least 0.8 heights of ground
    for axis in (0, 2):
        centre, half = (lo[axis] + hi[axis]) / 2, max((hi[axis] - lo[axis]) / 2, 0.4 * height)
        lo[axis], hi[axis] = centre - half, centre + half
    return lo, hi


def _scene(
    joints_m: np.ndarray,
    skel: Skeleton,
    *,
    fps: float,
    caption: str | None,
    size: tuple[int, int],
    elev: float,
    azim: float,
    show_clock: bool = True,
    show_legend: bool = True,
):
    """The clip's `fastrender.Scene`: joints (T, J, 3) in metres, the skeleton's chains and
    sides, the fixed bounds."""
    from dcmotion.io.fastrender import Scene

    colors = {"left": LEFT_COLOR, "right": RIGHT_COLOR, "center": CENTER_COLOR}
    return Scene(
        joints_m,
        chains=[list(c) for c in skel.kinematic_chains],
        sides=chain_sides(skel),
        colors=colors,
        root=skel.root,
        head=skel.kinematic_chains[_spine_chain(skel)][-1],
        bounds=_bounds(joints_m),
        fps=fps,
        caption=caption,
        size=size,
        elev=elev,
        azim=azim,
        show_clock=show_clock,
        show_legend=show_legend,
    )


def _spine_chain(skel: Skeleton) -> int:
    """Index of the centre chain (spine to head); the head is its last joint."""
    sides = chain_sides(skel)
    return sides.index("center") if "center" in sides else 0


def _legend(fig, font: float, x: float, y: float) -> None:
    """'left' in the left colour and 'right' in the right colour, at figure fraction (x, y)."""
    step = 3.2 * font / 72 * _DPI / fig.bbox.width
    for i, (label, rgb) in enumerate((("left", LEFT_COLOR), ("right", RIGHT_COLOR))):
        fig.text(x + i * step, y, label, color=_hex(rgb), fontsize=font, fontweight="bold")


def render_frames(
    joints,
    skeleton: str | Skeleton = "t2m",
    *,
    caption: str | None = None,
    fps: float | None = None,
    size: tuple[int, int] = (480, 480),
    elev: float = 20.0,
    azim: float = -60.0,
    frames: Sequence[int] | None = None,
    show_clock: bool = True,
    show_legend: bool = True,
) -> np.ndarray:
    """Draw a motion as stick-figure images.

    Args:
        joints: (T, J, 3) positions in the skeleton's units (metres for t2m), Y up.
        skeleton: `"t2m"`, `"kit"` or a `Skeleton`.
        caption: drawn as the title, wrapped to the width (at most three lines).
        fps: frame rate for the clock in the corner; the skeleton's (20 t2m, 12.5 kit) if None.
        size: (width, height) in pixels.
        elev, azim: camera elevation and azimuth in degrees, matplotlib's convention on the
            drawn axes (x, -z, y). The default looks at the canonical pose (facing +Z) from the
            front, a little from its left and from above.
        frames: the frame indices to draw; all if None.
        show_clock, show_legend: the time in the lower right, the side colours in the lower left.
    Returns:
        (N, H, W, 3) uint8, N = len(frames) or T.
    """
    skel = get_skeleton(skeleton)
    joints = _check_joints(joints, skel, min_frames=1)
    indices = range(len(joints)) if frames is None else [int(i) for i in frames]
    for i in indices:
        if not 0 <= i < len(joints):
            raise ValueError(f"frame index {i} out of range for a motion of {len(joints)} frames")
    scene = _scene(
        joints * skel.unit_scale,
        skel,
        fps=_check_fps(fps, skel),
        caption=caption,
        size=size,
        elev=elev,
        azim=azim,
        show_clock=show_clock,
        show_legend=show_legend,
    )
    width, height = size
    out = np.empty((len(indices), height, width, 3), dtype=np.uint8)
    for n, t in enumerate(indices):
        out[n] = scene.frame(t)
    return out


def _write_video(path: Path, scene, fps: float, suffix: str) -> None:
    """Draw every frame of `scene` (a `fastrender.Scene`) into `path`, one frame at a time."""
    n = len(scene.joints)
    if suffix == ".gif":
        _write_gif(path, (scene.image(t) for t in range(n)), fps)
    else:
        _write_mp4(path, (scene.frame(t) for t in range(n)), fps, scene.size)


def _write_gif(path: Path, images: Iterator, fps: float) -> None:
    """Palette images sharing one palette (no flicker, no per-frame quantising), one byte a
    pixel; Pillow stores each frame as the rectangle that changed. GIF stores delays in
    1/100 s: exact for 20 and 12.5 fps."""
    images = list(images)
    images[0].save(
        path,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=round(1000.0 / fps),
        loop=0,
        optimize=False,  # the palette is already minimal
    )


def _write_mp4(path: Path, frames: Iterator[np.ndarray], fps: float, size: tuple[int, int]) -> None:
    """H.264 in yuv420p (plays everywhere; needs even sizes), streamed to imageio's ffmpeg."""
    import imageio_ffmpeg

    writer = imageio_ffmpeg.write_frames(
        str(path),
        size,
        fps=fps,
        codec="libx264",
        pix_fmt_out="yuv420p",
        quality=8,
        macro_block_size=2,
        ffmpeg_log_level="error",
        output_params=["-preset", "veryfast"],
    )
    writer.send(None)  # start ffmpeg
    try:
        for frame in frames:
            writer.send(np.ascontiguousarray(frame))
    finally:
        writer.close()


def render_motion(
    path: str | os.PathLike,
    joints,
    skeleton: str | Skeleton = "t2m",
    *,
    caption: str | None = None,
    fps: float | None = None,
    size: tuple[int, int] = (480, 480),
    elev: float = 20.0,
    azim: float = -60.0,
) -> Path:
    """Render a motion to a `.gif` or `.mp4` (chosen by the suffix), atomically.

    Args:
        path: the output file; its folder is created if missing.
        joints: (T, J, 3), T >= 2, in the skeleton's units.
        fps: playback rate; the skeleton's (20 t2m, 12.5 kit) if None. GIF rounds each frame's
            delay to 10 ms.
        Other arguments as in `render_frames`; MP4 sizes are rounded down to even numbers.
    Returns:
        the path written.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(
            f"{path}: unknown video format {path.suffix!r}; expected one of {VIDEO_SUFFIXES}"
        )
    skel = get_skeleton(skeleton)
    joints = _check_joints(joints, skel, min_frames=2)
    fps = _check_fps(fps, skel)
    if suffix == ".mp4":
        size = (size[0] // 2 * 2, size[1] // 2 * 2)
    with atomic_path(path) as tmp:  # checks the folder before the (slower) drawing
        scene = _scene(
            joints * skel.unit_scale,
            skel,
            fps=fps,
            caption=caption,
            size=size,
            elev=elev,
            azim=azim,
        )
        _write_video(tmp, scene, fps, suffix)
    return path


def save_contact_sheet(
    path: str | os.PathLike,
    joints,
    skeleton: str | Skeleton = "t2m",
    *,
    frames: int | Sequence[int] = 6,
    caption: str | None = None,
    fps: float | None = None,
    tile_size: tuple[int, int] = (320, 320),
    elev: float = 20.0,
    azim: float = -60.0,
) -> Path:
    """Save several frames side by side as one PNG (one frame: a still), atomically.

    Args:
        path: the `.png` to write.
        joints: (T, J, 3) in the skeleton's units.
        frames: how many frames, evenly spaced from first to last, or the frame indices.
        caption: written once above the tiles; each tile shows its time in seconds.
        tile_size: (width, height) of each tile in pixels.
    Returns:
        the path written.
    """
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"{path}: a contact sheet is a .png, got {path.suffix!r}")
    skel = get_skeleton(skeleton)
    joints = _check_joints(joints, skel, min_frames=1)
    if isinstance(frames, (int, np.integer)):
        if frames < 1:
            raise ValueError(f"frames must be at least 1, got {frames}")
        indices = np.unique(np.linspace(0, len(joints) - 1, int(frames)).round().astype(int))
    else:
        indices = [int(i) for i in frames]
        if not indices:
            raise ValueError("frames: no frame indices given")
    tiles = render_frames(
        joints,
        skel,
        fps=fps,
        size=tile_size,
        elev=elev,
        azim=azim,
        frames=indices,
        show_legend=False,
    )
    sheet = np.concatenate(list(tiles), axis=1)  # (H, N * W, 3)
    sheet = np.concatenate((_header(caption, sheet.shape[1]), sheet), axis=0)
    import imageio.v3 as iio

    with atomic_path(path) as tmp:
        iio.imwrite(tmp, sheet, extension=".png", plugin="pillow")
    return path


def _header(caption: str | None, width: int) -> np.ndarray:
    """A white band (h, width, 3) uint8: the caption centred, the side legend at the left (on a
    line of its own below the caption when the sheet is too narrow for both)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    font = 12.0
    char_px = font * _DPI / 72 * 0.52
    legend_px = 16 + 6.4 * font / 72 * _DPI
    # centred on the sheet and wrapped to keep clear of the legend on either side
    beside = width - 2 * legend_px >= 24 * char_px
    wrapped = ""
    if caption:
        room = width - 2 * legend_px if beside else width - 16
        wrapped = textwrap.fill(
            caption.strip(), width=max(12, int(room / char_px)), max_lines=4, placeholder=" ..."
        )
    lines = (wrapped.count("\n") + 1 if wrapped else 0) + (0 if beside and wrapped else 1)
    line_px = font * 1.4 / 72 * _DPI
    height = int(lines * line_px + 12)
    fig = Figure(figsize=(width / _DPI, height / _DPI), dpi=_DPI)
    canvas = FigureCanvasAgg(fig)
    if wrapped:
        fig.text(
            0.5,
            (height - 6) / height,
            wrapped,
            ha="center",
            va="top",
            fontsize=font,
            linespacing=1.2,
        )
    legend_y = height / 2 - font / 2 / 72 * _DPI if beside and wrapped else 6.0  # pixels
    _legend(fig, font, 8 / width, legend_y / height)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
