"""Looking at motion: joints (T, J, 3) -> a 3-D stick-figure GIF or MP4, frames, or a PNG sheet.

What a viewer sees, and why:

- Left limbs blue, right limbs orange, spine and head dark grey (the Okabe-Ito pair, which stays
  distinct for colour-blind viewers); a small legend says which is which. "Left" is the
  skeleton's own definition, `face_joints` and `foot_joints_left/right` (the indices the features
  are built from), not the joint names, which are informative only for KIT.
- The data is Y up and right-handed; matplotlib's vertical axis is z, so a data point (x, y, z)
  is drawn at (x, -z, y). That is a rotation (determinant +1), not an axis swap, so the figure is
  not mirrored: a body facing +Z with its left at +X shows its left on the viewer's right when
  seen from the front.
- The camera, the bounds (equal aspect, from the whole clip) and the ground are fixed for the
  clip, so the figure never jumps. The ground is the plane y = 0 with a 0.5 m grid; the root's
  path is drawn on it, the part already walked in a darker line.
- Positions are converted to metres with `skeleton.unit_scale` first (KIT is in millimetre-ish
  units), so the grid and the camera mean the same for every skeleton.

Speed: one figure per clip, drawn once with the static parts (ground, grid, path, title, legend);
each frame restores that background and draws only the bones, their shadows, the walked path and
the clock (matplotlib blitting). 116 frames at 480 x 480 take about 0.7 s to draw (1.0 s when
redrawing the whole figure each frame) and 1.4 s to a finished GIF on two CPU cores. Frames
stream into the writers, so a long clip needs no more memory than a few frames (MP4) or one byte
a pixel (GIF).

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
from dcmotion.motion import (
    SKELETONS, MotionShapeError, Normalizer, Skeleton, feature_layout, features_to_joints,
    get_skeleton,
)  # fmt: skip

__all__ = [
    "LEFT_COLOR", "RIGHT_COLOR", "CENTER_COLOR", "VIDEO_SUFFIXES", "render_frames",
    "render_motion", "save_contact_sheet", "chain_sides", "infer_skeleton", "load_joints",
]  # fmt: skip

#: Bone colours as RGB in 0..255 (Okabe-Ito blue, vermillion, near-black).
LEFT_COLOR = (0, 114, 178)
RIGHT_COLOR = (213, 94, 0)
CENTER_COLOR = (51, 51, 51)

#: Output formats `render_motion` chooses from the file's suffix.
VIDEO_SUFFIXES = (".gif", ".mp4")

_GROUND_COLOR = (0.93, 0.93, 0.93)
_GRID_COLOR = (0.75, 0.75, 0.75)
_PATH_COLOR = (0.55, 0.55, 0.55)
_GRID_STEP_M = 0.5
_DPI = 100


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
            f"joints: motion has {joints.shape[0]} frame(s), at least {min_frames} needed to "
            "render"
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
        array = Normalizer(stats["mean"], stats["std"], skeleton=skel.name).denormalize(
            array.astype(np.float32)
        )
    if is_features:
        joints = features_to_joints(np.asarray(array, dtype=np.float32), skel)
    else:
        joints = np.asarray(array, dtype=np.float32)
    if limits:
        lim.check_frames(len(joints), path, MotionFileError, skel.fps)
        lim.check_positions(joints * skel.unit_scale, path, MotionFileError)
    return joints, skel


# --- the scene -----------------------------------------------------------------------------------
def _to_plot(points: np.ndarray) -> np.ndarray:
    """Data (x, y, z), Y up -> matplotlib (x, -z, y), Z up: a rotation, so nothing is mirrored."""
    return np.stack((points[..., 0], -points[..., 2], points[..., 1]), axis=-1)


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


class _Scene:
    """One matplotlib figure for a whole clip; `frame(t)` returns frame t as (H, W, 3) uint8."""

    def __init__(
        self,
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
    ) -> None:
        # Figure and the Agg canvas directly, never pyplot: no global state, no screen needed.
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from mpl_toolkits.mplot3d.art3d import Poly3DCollection

        self.joints = joints_m
        self.fps = fps
        self.size = size
        self.chains = [list(c) for c in skel.kinematic_chains]
        self.root = skel.root
        width, height = size
        if width < 64 or height < 64:
            raise ValueError(f"size must be at least 64 x 64 pixels, got {width} x {height}")
        self.fig = Figure(figsize=(width / _DPI, height / _DPI), dpi=_DPI)
        self.canvas = FigureCanvasAgg(self.fig)
        font = max(7.0, min(11.0, width / 48))
        title_lines = 0
        if caption:
            chars = max(20, int(width / (font * _DPI / 72 * 0.52)))
            wrapped = textwrap.fill(caption.strip(), width=chars, max_lines=3, placeholder=" ...")
            title_lines = wrapped.count("\n") + 1
            self.fig.suptitle(wrapped, fontsize=font, y=0.99, va="top")
        text_h = font / 72 * _DPI / height  # one line of text, in figure fraction
        top = 1.0 - (title_lines * 1.35 * text_h + 4 / height) if caption else 1.0
        bottom = 1.6 * text_h  # the legend and the clock live below the scene
        ax = self.fig.add_axes((0.0, bottom, 1.0, top - bottom), projection="3d")
        self.ax = ax
        ax.set_axis_off()
        ax.patch.set_visible(False)
        ax.computed_zorder = False  # explicit layers: ground < path < bones
        ax.set_proj_type("persp", focal_length=2.0)
        ax.view_init(elev=elev, azim=azim)

        lo, hi = _bounds(joints_m)
        plo, phi = _to_plot(lo), _to_plot(hi)
        plo, phi = np.minimum(plo, phi), np.maximum(plo, phi)
        ax.set_xlim(plo[0], phi[0])
        ax.set_ylim(plo[1], phi[1])
        ax.set_zlim(plo[2], phi[2])
        # ground: a light plane at y = 0 and a grid every 0.5 m
        x0, x1, z0, z1 = lo[0], hi[0], lo[2], hi[2]
        corners = _to_plot(np.array([[x0, 0, z0], [x1, 0, z0], [x1, 0, z1], [x0, 0, z1]]))
        self._fit_camera(plo, phi, np.concatenate((corners, _to_plot(joints_m.reshape(-1, 3)))))
        ax.add_collection3d(
            Poly3DCollection([corners], facecolors=[_GROUND_COLOR], edgecolors="none", zorder=0)
        )
        for x in np.arange(np.ceil(x0 / _GRID_STEP_M), np.floor(x1 / _GRID_STEP_M) + 1):
            seg = _to_plot(np.array([[x * _GRID_STEP_M, 0, z0], [x * _GRID_STEP_M, 0, z1]]))
            ax.plot(*seg.T, color=_GRID_COLOR, lw=0.6, zorder=1)
        for z in np.arange(np.ceil(z0 / _GRID_STEP_M), np.floor(z1 / _GRID_STEP_M) + 1):
            seg = _to_plot(np.array([[x0, 0, z * _GRID_STEP_M], [x1, 0, z * _GRID_STEP_M]]))
            ax.plot(*seg.T, color=_GRID_COLOR, lw=0.6, zorder=1)

        # the root's whole path on the ground, faint; the walked part is redrawn per frame
        path = joints_m[:, self.root].copy()
        path[:, 1] = 0.0
        self.path = _to_plot(path)
        ax.plot(*self.path.T, color=_PATH_COLOR, lw=1.0, ls=(0, (2, 2)), zorder=2)

        if show_legend:
            _legend(self.fig, font, 0.02, 0.5 * text_h)

        # animated artists, drawn per frame on top of the saved background
        (self.walked,) = ax.plot([], [], [], color=(0.3, 0.3, 0.3), lw=1.6, zorder=3, animated=True)
        lw = max(2.0, width / 160)
        colors = {"left": LEFT_COLOR, "right": RIGHT_COLOR, "center": CENTER_COLOR}
        # the skeleton's shadow on the ground (straight down): a foot on the ground touches it
        self.shadows = []
        for _ in self.chains:
            (shadow,) = ax.plot([], [], [], color=(0.78, 0.78, 0.78), lw=lw, zorder=3,
                                solid_capstyle="round", animated=True)  # fmt: skip
            self.shadows.append(shadow)
        self.bones = []
        for side in chain_sides(skel):
            (line,) = ax.plot(
                [], [], [], color=_hex(colors[side]), lw=lw, solid_capstyle="round", zorder=4,
                animated=True,
            )  # fmt: skip
            self.bones.append(line)
        (self.head,) = ax.plot(
            [], [], [], "o", color=_hex(CENTER_COLOR), ms=lw * 2.2, zorder=5, animated=True
        )
        self.head_joint = skel.kinematic_chains[_spine_chain(skel)][-1]
        self.clock = (
            self.fig.text(0.98, 0.5 * text_h, "", ha="right", fontsize=font * 0.9, color="0.35",
                          animated=True)  # fmt: skip
            if show_clock
            else None
        )
        # direction towards the camera in data coordinates, to draw near chains last
        e, a = np.deg2rad(elev), np.deg2rad(azim)
        self.towards_camera = np.array([np.cos(e) * np.cos(a), np.sin(e), -np.cos(e) * np.sin(a)])

        for artist in (*ax.collections, *ax.lines):
            artist.set_clip_on(False)  # panning moved the axes box; the fit keeps all in view
        self.canvas.draw()
        self.background = self.canvas.copy_from_bbox(self.fig.bbox)

    def _fit_camera(self, plo: np.ndarray, phi: np.ndarray, content: np.ndarray) -> None:
        """Equal aspect, then zoom and pan so that `content` fills the space below the title.

        `content` (N, 3), in drawn coordinates, is every joint of every frame plus the ground's
        corners, so the whole motion stays in view whatever the camera angle. Zoom scales the
        picture about the axes' centre, so panning moves the axes themselves; perspective makes
        both slightly non-linear, hence a few refinements.
        """
        from mpl_toolkits.mplot3d import proj3d

        ax, fig = self.ax, self.fig
        area = ax.get_position(original=True).transformed(fig.transFigure)  # pixels
        zoom = 1.0
        for _ in range(4):
            ax.set_box_aspect(phi - plo, zoom=zoom)  # sides proportional to ranges: equal aspect
            ax.apply_aspect()
            xs, ys, _ = proj3d.proj_transform(*content.T, ax.get_proj())
            xy = ax.transData.transform(np.stack((xs, ys), axis=-1))
            lo, hi = xy.min(0), xy.max(0)
            scale = 0.94 * min(area.width / (hi[0] - lo[0]), area.height / (hi[1] - lo[1]))
            zoom *= scale
            centre = np.array([(ax.bbox.x0 + ax.bbox.x1) / 2, (ax.bbox.y0 + ax.bbox.y1) / 2])
            after = centre + ((lo + hi) / 2 - centre) * scale
            shift = np.array([(area.x0 + area.x1) / 2, (area.y0 + area.y1) / 2]) - after
            pos = ax.get_position(original=True)
            ax.set_position(pos.translated(shift[0] / fig.bbox.width, shift[1] / fig.bbox.height))
        ax.set_box_aspect(phi - plo, zoom=zoom)

    def frame(self, t: int) -> np.ndarray:
        self.canvas.restore_region(self.background)
        pose = self.joints[t]
        self.walked.set_data_3d(*self.path[: t + 1].T)
        self.ax.draw_artist(self.walked)
        flat = pose.copy()
        flat[:, 1] = 0.0
        for shadow, chain in zip(self.shadows, self.chains):
            shadow.set_data_3d(*_to_plot(flat[chain]).T)
            self.ax.draw_artist(shadow)
        depth = [pose[chain].mean(0) @ self.towards_camera for chain in self.chains]
        for i in np.argsort(depth):  # far chains first, so the near limb is on top
            self.bones[i].set_data_3d(*_to_plot(pose[self.chains[i]]).T)
            self.ax.draw_artist(self.bones[i])
        head = _to_plot(pose[[self.head_joint]])
        self.head.set_data_3d(*head.T)
        self.ax.draw_artist(self.head)
        if self.clock is not None:
            n = len(self.joints)
            self.clock.set_text(f"{t / self.fps:5.2f} s   {t + 1}/{n}")
            self.fig.draw_artist(self.clock)
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()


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
    scene = _Scene(
        joints * skel.unit_scale, skel, fps=_check_fps(fps, skel), caption=caption, size=size,
        elev=elev, azim=azim, show_clock=show_clock, show_legend=show_legend,
    )  # fmt: skip
    width, height = size
    out = np.empty((len(indices), height, width, 3), dtype=np.uint8)
    for n, t in enumerate(indices):
        out[n] = scene.frame(t)
    return out


def _write_video(path: Path, scene: _Scene, fps: float, suffix: str) -> None:
    """Draw every frame of `scene` into `path`, one frame at a time (long clips fit in memory)."""
    frames = (scene.frame(t) for t in range(len(scene.joints)))
    if suffix == ".gif":
        # one palette for the whole clip (no flicker), from a few frames spread over it
        step = max(1, len(scene.joints) // 8)
        sample = [scene.frame(t) for t in range(0, len(scene.joints), step)]
        _write_gif(path, frames, fps, np.concatenate(sample, axis=0))
    else:
        _write_mp4(path, frames, fps, scene.size)


def _write_gif(path: Path, frames: Iterator[np.ndarray], fps: float, sample: np.ndarray) -> None:
    """Pillow directly, with one palette: about 4x faster than quantising each frame on its own,
    and one byte a pixel in memory. GIF stores delays in 1/100 s: exact for 20 and 12.5 fps."""
    from PIL import Image

    palette = Image.fromarray(sample).quantize(colors=255, method=Image.Quantize.MAXCOVERAGE)
    images = [
        Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames
    ]
    images[0].save(
        path, format="GIF", save_all=True, append_images=images[1:],
        duration=round(1000.0 / fps), loop=0,
    )  # fmt: skip


def _write_mp4(
    path: Path, frames: Iterator[np.ndarray], fps: float, size: tuple[int, int]
) -> None:
    """H.264 in yuv420p (plays everywhere; needs even sizes), streamed to imageio's ffmpeg."""
    import imageio_ffmpeg

    writer = imageio_ffmpeg.write_frames(
        str(path), size, fps=fps, codec="libx264", pix_fmt_out="yuv420p", quality=8,
        macro_block_size=2, ffmpeg_log_level="error",
    )  # fmt: skip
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
        scene = _Scene(
            joints * skel.unit_scale, skel, fps=fps, caption=caption, size=size, elev=elev,
            azim=azim,
        )  # fmt: skip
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
        joints, skel, fps=fps, size=tile_size, elev=elev, azim=azim, frames=indices,
        show_legend=False,
    )  # fmt: skip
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
        wrapped = textwrap.fill(caption.strip(), width=max(12, int(room / char_px)),
                                max_lines=4, placeholder=" ...")  # fmt: skip
    lines = (wrapped.count("\n") + 1 if wrapped else 0) + (0 if beside and wrapped else 1)
    line_px = font * 1.4 / 72 * _DPI
    height = int(lines * line_px + 12)
    fig = Figure(figsize=(width / _DPI, height / _DPI), dpi=_DPI)
    canvas = FigureCanvasAgg(fig)
    if wrapped:
        fig.text(0.5, (height - 6) / height, wrapped, ha="center", va="top", fontsize=font,
                 linespacing=1.2)  # fmt: skip
    legend_y = height / 2 - font / 2 / 72 * _DPI if beside and wrapped else 6.0  # pixels
    _legend(fig, font, 8 / width, legend_y / height)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
