"""The stick-figure scene drawn with Pillow: our own camera, 2-D drawing, a fixed palette.

`dcmotion.io.render` (its module docstring has what the picture shows and why) draws every
frame through this module. A matplotlib 3-D figure spends most of its time laying out artists it
redraws unchanged; a stick figure needs none of that: the joints are projected here with a
pinhole camera and the bones drawn as 2-D lines.

The camera (data coordinates, metres, Y up, right-handed):
- `elev`, `azim` in degrees keep the meaning they have in matplotlib on the drawn axes
  (x, -z, y): the eye lies in the direction (cos e cos a, sin e, -cos e sin a) from the scene's
  centre. Screen right is forward x up, screen up is right x forward, so the picture is a
  rotation of the scene and never its mirror image.
- The eye sits `EYE_DISTANCE` bounding-sphere radii from the centre (perspective close to
  matplotlib's `focal_length=2`); x_screen = (p - eye) . right / depth, likewise y.
- The projection of every joint of every frame and of the ground's corners is scaled and
  centred to fill 94% of the area below the title: the whole clip stays in view, the camera
  never moves.

What makes it fast (196 frames at 480 x 480: well under a second to a finished GIF):
- Everything that does not move (ground, 0.5 m grid, the root's whole path, title, legend) is
  drawn once, at twice the size and reduced (smooth edges), then mapped to a palette of at most
  248 colours; the moving parts use reserved palette entries of their own.
- Each frame is a copy of that palette image with the bones, their shadows, the walked path, the
  head and the clock drawn on it in palette indices: no per-frame colour quantisation, and GIF
  frames are written as they are (Pillow stores only the rectangle that changed).
- The clock's text (it sits on the white page below the ground) is drawn as a coverage mask and
  mapped to a ramp of greys reserved in the palette.

Bones are drawn without antialiasing (Pillow draws wide lines aliased); joints are round discs,
so the chains have round joins and caps like matplotlib's `solid_capstyle="round"`.
"""

from __future__ import annotations

import importlib.util
import textwrap
from functools import lru_cache
from pathlib import Path

import numpy as np

__all__ = ["Camera", "Scene", "EYE_DISTANCE", "DPI"]

#: Points to pixels: font sizes and line widths are given in points at this many dots per inch.
DPI = 100
#: Eye distance from the scene's centre, in bounding-sphere radii.
EYE_DISTANCE = 4.0
#: Share of the scene area the clip's projection fills.
FILL = 0.94
#: Colours (RGB 0..255) of what does not depend on the skeleton's sides.
GROUND_COLOR = (237, 237, 237)
GRID_COLOR = (191, 191, 191)
PATH_COLOR = (140, 140, 140)
WALKED_COLOR = (77, 77, 77)
SHADOW_COLOR = (199, 199, 199)
CLOCK_COLOR = (89, 89, 89)
GRID_STEP_M = 0.5
#: Shades of the clock's antialiased text (white, ..., CLOCK_COLOR).
CLOCK_LEVELS = 8
#: Background supersampling factor (drawn this many times larger, then reduced).
SUPERSAMPLE = 2


def _pt(points: float) -> float:
    """Points to pixels at `DPI`."""
    return points * DPI / 72.0


def _width(points: float) -> int:
    """A line width in points as whole pixels, rounded up (aliased lines look thinner than
    antialiased ones of the same width)."""
    return max(1, int(np.ceil(_pt(points) - 0.05)))


@lru_cache(maxsize=16)
def _font(size_px: int, bold: bool = False):
    """DejaVu Sans (matplotlib's default face, shipped with matplotlib) at `size_px` pixels."""
    from PIL import ImageFont

    name = "DejaVuSans-Bold.ttf" if bold else "DejaVuSans.ttf"
    # the package's folder without importing matplotlib (its import takes about half a second)
    spec = importlib.util.find_spec("matplotlib")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("matplotlib is not installed; its DejaVu Sans font draws the text")
    path = Path(spec.submodule_search_locations[0]) / "mpl-data" / "fonts" / "ttf" / name
    return ImageFont.truetype(str(path), size=max(1, int(round(size_px))))


class Camera:
    """A pinhole camera looking at `centre` from the direction given by `elev`, `azim` (degrees).

    `project(points (..., 3))` -> (..., 2) screen coordinates (x right, y up), in units of the
    depth; `fit` then maps them to pixels.
    """

    def __init__(self, centre: np.ndarray, radius: float, elev: float, azim: float) -> None:
        e, a = np.deg2rad(elev), np.deg2rad(azim)
        self.towards = np.array([np.cos(e) * np.cos(a), np.sin(e), -np.cos(e) * np.sin(a)])
        self.eye = np.asarray(centre, dtype=np.float64) + EYE_DISTANCE * radius * self.towards
        forward = -self.towards
        up = np.array([0.0, 1.0, 0.0])
        right = np.cross(forward, up)
        if np.linalg.norm(right) < 1e-9:  # looking straight down or up: any right will do
            right = np.array([1.0, 0.0, 0.0])
        self.right = right / np.linalg.norm(right)
        self.up = np.cross(self.right, forward)
        self.forward = forward
        self.scale = 1.0
        self.offset = np.zeros(2)

    def project(self, points: np.ndarray) -> np.ndarray:
        rel = np.asarray(points, dtype=np.float64) - self.eye
        depth = np.maximum(rel @ self.forward, 1e-6)
        return np.stack((rel @ self.right / depth, rel @ self.up / depth), axis=-1)

    def fit(self, content: np.ndarray, box: tuple[float, float, float, float]) -> None:
        """Scale and centre so that `content` (N, 3) fills `FILL` of `box` (x0, y0, x1, y1)
        pixels, y down."""
        uv = self.project(content)
        lo, hi = uv.min(0), uv.max(0)
        x0, y0, x1, y1 = box
        span = np.maximum(hi - lo, 1e-9)
        self.scale = FILL * min((x1 - x0) / span[0], (y1 - y0) / span[1])
        mid = (lo + hi) / 2
        self.offset = np.array(
            [(x0 + x1) / 2 - mid[0] * self.scale, (y0 + y1) / 2 + mid[1] * self.scale]
        )

    def pixels(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) data points -> (..., 2) pixel coordinates (x right, y down), float."""
        uv = self.project(points)
        return np.stack(
            (self.offset[0] + uv[..., 0] * self.scale, self.offset[1] - uv[..., 1] * self.scale),
            axis=-1,
        )


class Scene:
    """One clip's scene; `image(t)` is frame t as a palette ("P") image, `frame(t)` as RGB.

    Args:
        joints_m: (T, J, 3) positions in metres, Y up.
        chains: the skeleton's kinematic chains (joint indices); `sides` their "left" / "right"
            / "center"; `colors` side -> RGB; `root`, `head`: joint indices.
        bounds: (lo, hi) per data axis in metres (the ground's extent; `render._bounds`).
        Other arguments as in `dcmotion.io.render.render_frames`.
    """

    def __init__(
        self,
        joints_m: np.ndarray,
        *,
        chains: list[list[int]],
        sides: list[str],
        colors: dict[str, tuple[int, int, int]],
        root: int,
        head: int,
        bounds: tuple[np.ndarray, np.ndarray],
        fps: float,
        caption: str | None,
        size: tuple[int, int],
        elev: float,
        azim: float,
        show_clock: bool = True,
        show_legend: bool = True,
    ) -> None:
        from PIL import Image, ImageDraw

        width, height = size
        if width < 64 or height < 64:
            raise ValueError(f"size must be at least 64 x 64 pixels, got {width} x {height}")
        self.joints = np.asarray(joints_m, dtype=np.float64)
        self.fps = fps
        self.size = size
        self.chains = [list(c) for c in chains]
        self.sides = list(sides)
        self.show_clock = show_clock
        n_frames = len(self.joints)

        # --- layout (as matplotlib lays out the old figure: fractions of the height) --------
        font_pt = max(7.0, min(11.0, width / 48))
        font_px = _pt(font_pt)
        self.font_px = font_px
        title = None
        if caption:
            chars = max(20, int(width / (font_px * 0.52)))
            title = textwrap.fill(caption.strip(), width=chars, max_lines=3, placeholder=" ...")
        title_lines = title.count("\n") + 1 if title else 0
        top = title_lines * 1.35 * font_px + 4 if title else 0.0
        bottom = height - 1.6 * font_px
        box = (0.0, top, float(width), bottom)

        # --- camera ------------------------------------------------------------------------
        lo, hi = (np.asarray(b, dtype=np.float64) for b in bounds)
        x0, x1, z0, z1 = lo[0], hi[0], lo[2], hi[2]
        corners = np.array([[x0, 0, z0], [x1, 0, z0], [x1, 0, z1], [x0, 0, z1]])
        centre = (lo + hi) / 2
        radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)
        self.camera = cam = Camera(centre, radius, elev, azim)
        cam.fit(np.concatenate((corners, self.joints.reshape(-1, 3))), box)

        # every frame's pixels at once: bones (T, J, 2), shadows (T, J, 2), root path (T, 2)
        self.px = cam.pixels(self.joints)
        flat = self.joints.copy()
        flat[..., 1] = 0.0
        self.shadow_px = cam.pixels(flat)
        self.path_px = self.shadow_px[:, root]
        # chains drawn far to near, so the near limb is on top
        depth = np.stack([self.joints[:, c].mean(1) @ cam.towards for c in self.chains], axis=1)
        self.order = np.argsort(depth, axis=1, kind="stable")  # (T, chains)
        self.head = head
        lw = max(2.0, width / 160)  # points
        self.bone_width = _width(lw)
        self.head_radius = _pt(lw * 2.2 + 1.0) / 2  # matplotlib's marker size plus its edge

        # --- the static background, supersampled ------------------------------------------
        s = SUPERSAMPLE
        big = Image.new("RGB", (width * s, height * s), (255, 255, 255))
        draw = ImageDraw.Draw(big)

        def flat_px(points):  # (N, 3) -> list of (x, y) at the supersampled size
            return [tuple(p) for p in (cam.pixels(points) * s).tolist()]

        draw.polygon(flat_px(corners), fill=GROUND_COLOR)
        grid_w = max(1, int(round(_pt(0.6) * s)))
        for x in np.arange(np.ceil(x0 / GRID_STEP_M), np.floor(x1 / GRID_STEP_M) + 1):
            xm = x * GRID_STEP_M
            draw.line(flat_px(np.array([[xm, 0, z0], [xm, 0, z1]])), fill=GRID_COLOR, width=grid_w)
        for z in np.arange(np.ceil(z0 / GRID_STEP_M), np.floor(z1 / GRID_STEP_M) + 1):
            zm = z * GRID_STEP_M
            draw.line(flat_px(np.array([[x0, 0, zm], [x1, 0, zm]])), fill=GRID_COLOR, width=grid_w)
        path_w = max(1, int(round(_pt(1.0) * s)))
        for a, b in _dashes(self.path_px * s, on=_pt(2.0) * s, off=_pt(2.0) * s):
            draw.line([tuple(a), tuple(b)], fill=PATH_COLOR, width=path_w)
        background = big.reduce(s) if s > 1 else big

        # text at the final size (Pillow antialiases glyphs itself)
        draw = ImageDraw.Draw(background)
        if title:
            font = _font(font_px)
            line_h = 1.2 * font_px
            for i, line in enumerate(title.split("\n")):
                draw.text(
                    (width / 2, 0.01 * height + i * line_h),
                    line,
                    fill=(0, 0, 0),
                    font=font,
                    anchor="mt",
                )
        baseline = height - 0.5 * font_px
        if show_legend:
            bold = _font(font_px, bold=True)
            step = 3.2 * font_px
            for i, (label, side) in enumerate((("left", "left"), ("right", "right"))):
                draw.text(
                    (0.02 * width + i * step, baseline),
                    label,
                    fill=colors[side],
                    font=bold,
                    anchor="ls",
                )
        self.background_rgb = background

        # --- the palette: the background's colours, then entries for what moves -----------
        # the clock's antialiased text is a ramp from the page's white to its grey
        moving = {
            "walked": WALKED_COLOR,
            "shadow": SHADOW_COLOR,
            **{side: colors[side] for side in ("left", "right", "center")},
        }
        ramp = [
            tuple(int(round(255 + (c - 255) * k / (CLOCK_LEVELS - 1))) for c in CLOCK_COLOR)
            for k in range(1, CLOCK_LEVELS)
        ]
        reserved = len(moving) + len(ramp)
        base = background.quantize(
            colors=256 - reserved, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE
        )
        palette = base.getpalette()[: 3 * (256 - reserved)]
        palette += [0, 0, 0] * (256 - reserved - len(palette) // 3)
        self.index = {}
        for i, (name, rgb) in enumerate(moving.items()):
            self.index[name] = 256 - reserved + i
            palette += list(rgb)
        # index of clock level k (1..CLOCK_LEVELS - 1); level 0 keeps the background
        self.clock_index = np.arange(256 - len(ramp) - 1, 256, dtype=np.uint8)
        for rgb in ramp:
            palette += list(rgb)
        base.putpalette(bytes(palette))
        self.base = base
        # the clock's patch: lower right, as wide as its longest text
        self.clock_font = _font(font_px * 0.9)
        longest = self._clock_text(n_frames - 1, n_frames)
        left, top_, right, bottom_ = self.clock_font.getbbox(longest, anchor="rs")
        self.clock_xy = (0.98 * width, baseline)
        self.clock_box = (
            max(0, int(np.floor(self.clock_xy[0] + left)) - 1),
            max(0, int(np.floor(baseline + top_)) - 1),
            min(width, int(np.ceil(self.clock_xy[0] + right)) + 1),
            min(height, int(np.ceil(baseline + bottom_)) + 1),
        )
        self.clock_background = np.asarray(base.crop(self.clock_box))

    def _clock_text(self, t: int, n: int) -> str:
        return f"{t / self.fps:5.2f} s   {t + 1}/{n}"

    def _clock_patch(self, t: int):
        """The clock of frame t as a "P" patch: its text's coverage picks a ramp entry."""
        from PIL import Image, ImageDraw

        x0, y0, x1, y1 = self.clock_box
        mask = Image.new("L", (x1 - x0, y1 - y0), 0)
        ImageDraw.Draw(mask).text(
            (self.clock_xy[0] - x0, self.clock_xy[1] - y0),
            self._clock_text(t, len(self.joints)),
            fill=255,
            font=self.clock_font,
            anchor="rs",
        )
        level = (np.asarray(mask, dtype=np.uint16) * (CLOCK_LEVELS - 1) + 127) // 255
        patch = np.where(level > 0, self.clock_index[level], self.clock_background)
        return Image.frombytes("P", mask.size, patch.astype(np.uint8).tobytes())

    def image(self, t: int):
        """Frame t as a Pillow "P" image sharing the scene's palette."""
        from PIL import ImageDraw

        img = self.base.copy()
        if self.show_clock:
            img.paste(self._clock_patch(t), self.clock_box[:2])
        draw = ImageDraw.Draw(img)
        w = self.bone_width
        walked = [tuple(p) for p in self.path_px[: t + 1].tolist()]
        if len(walked) > 1:
            draw.line(walked, fill=self.index["walked"], width=_width(1.6), joint="curve")
        shadow = self.shadow_px[t]
        for chain in self.chains:
            _polyline(draw, shadow[chain], self.index["shadow"], w)
        pose = self.px[t]
        for i in self.order[t]:
            _polyline(draw, pose[self.chains[i]], self.index[self.sides[i]], w)
        x, y = pose[self.head]
        r = self.head_radius
        draw.ellipse((x - r, y - r, x + r, y + r), fill=self.index["center"])
        return img

    def frame(self, t: int) -> np.ndarray:
        """Frame t as (H, W, 3) uint8."""
        return np.asarray(self.image(t).convert("RGB"))


def _polyline(draw, points: np.ndarray, fill: int, width: int) -> None:
    """A chain (n, 2) pixels as a wide line with round joins and caps (a disc at each joint)."""
    pts = [tuple(p) for p in points.tolist()]
    draw.line(pts, fill=fill, width=width)
    r = width / 2
    for x, y in pts:
        draw.ellipse((x - r, y - r, x + r, y + r), fill=fill)


def _dashes(points: np.ndarray, on: float, off: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Cut the polyline (n, 2) into dashes `on` pixels long with `off`-pixel gaps."""
    out = []
    if len(points) < 2:
        return out
    seg = np.diff(points, axis=0)
    length = np.linalg.norm(seg, axis=1)
    cum = np.concatenate(([0.0], np.cumsum(length)))
    total = cum[-1]
    start = 0.0
    while start < total:
        end = min(start + on, total)
        out.append((_along(points, cum, start), _along(points, cum, end)))
        start = end + off
    return out


def _along(points: np.ndarray, cum: np.ndarray, s: float) -> np.ndarray:
    """The point at arc length s along the polyline (n, 2) with cumulative lengths cum (n,)."""
    i = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(points) - 2))
    span = cum[i + 1] - cum[i]
    u = 0.0 if span <= 0 else (s - cum[i]) / span
    return points[i] + u * (points[i + 1] - points[i])
