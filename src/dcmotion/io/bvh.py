"""BVH files: read any hierarchy, write t2m motions.

A BVH file is a HIERARCHY of joints, each with an OFFSET from its parent (the rest pose) and a
list of CHANNELS, followed by MOTION: a frame count, a frame time and one line of channel values
per frame, joints in the order the hierarchy lists them. The meaning used here is Blender's and
that of most tools:

- rotation channels are degrees, applied in the order listed: "Zrotation Xrotation Yrotation"
  is R = Rz Rx Ry acting on column vectors of the joint's frame (Euler order "ZXY" in
  `dcmotion.motion.rotation`'s convention);
- a position channel replaces the OFFSET's component on its axis (the root's translation;
  joints with 6 channels carry their own, usually constant, translation);
- global rotation G_j = G_parent R_j and position p_j = p_parent + G_parent t_j, with t_j the
  joint's local translation; a root's parent frame is the world;
- an End Site is an extra end point with an OFFSET and no channels.

Reading parses the MOTION block with numpy in one call and computes forward kinematics for all
frames at once (a loop over joints only), which is what makes a dataset of thousands of clips
convert in seconds; a malformed file raises `MotionFileError` naming the file, the line and what
was expected. A hand-written parser rather than a BVH package, measured on a 466-frame
Bandai-Namco clip: bvhio 1.5 takes 38 ms to parse and 220 ms to build its per-frame joint
hierarchy (Python objects per frame) against 9 ms here for parsing and forward kinematics;
pybvh 0.9 refuses the file (it does not model position channels below the root).

Writing (`t2m_to_bvh`, `write_bvh`) turns t2m joint positions (or HumanML3D features) into a
22-joint BVH in metres, Y up, that Blender imports with its default settings: the rigid
skeleton fitted by `dcmotion.motion.fit.fit_skeleton`, so reading the file back gives the
fitted joints (the input joints when they are rigid). Checked with
Blender 3.4's importer (defaults: scale 1, forward -Z, up Y): its bone heads equal the written
joints to 2e-6 m, a 1.68 m tall figure standing on Blender's floor (Z up). Blender keeps its
scene at 24 fps unless "Update Scene FPS" is ticked on import (the files are 20 fps).
"""

from __future__ import annotations

import functools
import io
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dcmotion.io.files import MotionFileError, atomic_write_text
from dcmotion.io.limits import MAX_FRAME_TIME_S, MIN_FRAME_TIME_S, check_positions
from dcmotion.motion.features import MotionShapeError, features_to_joints
from dcmotion.motion.fit import T2M_REST_DIRECTIONS, RigidMotion, fit_skeleton
from dcmotion.motion.layout import feature_layout
from dcmotion.motion.rotation import euler_to_matrix, matrix_to_euler, matrix_to_quat, unwrap_euler
from dcmotion.motion.skeleton import T2M

__all__ = [
    "BvhMotion",
    "CHANNEL_NAMES",
    "T2M_BVH_REST_DIRECTIONS",
    "T2M_BVH_END_SITES",
    "end_site_positions",
    "format_bvh",
    "parse_bvh",
    "read_bvh",
    "t2m_to_bvh",
    "tree_forward_kinematics",
    "write_bvh",
]

#: The six channel names of the format, in their usual spelling (matched case-insensitively).
CHANNEL_NAMES = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
_CHANNEL_LOOKUP = {name.lower(): name for name in CHANNEL_NAMES}


# --- the motion ----------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class BvhMotion:
    """The contents of a BVH file, plus forward kinematics.

    Joints are in file order, which is a depth-first order: every parent comes before its
    children. Positions (offsets, position channels) are in the file's units times the `scale`
    given to `read_bvh`; rotation channels are degrees.

    Attributes:
        joint_names: (J,) names.
        parents: (J,) parent indices, -1 for a root.
        offsets: (J, 3) OFFSETs.
        channels: per joint, its channel names in file order (`CHANNEL_NAMES` spellings).
        values: (T, C) channel values, one row per frame, joints and channels in file order.
        frame_time: seconds per frame.
        end_site_parents: (E,) the joint each End Site hangs from.
        end_site_offsets: (E, 3) their OFFSETs.
        source: where it came from (a path), used in messages.
    """

    joint_names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    values: np.ndarray
    frame_time: float
    end_site_parents: tuple[int, ...] = ()
    end_site_offsets: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    source: str = "<bvh>"

    def __post_init__(self) -> None:
        num = len(self.joint_names)
        offsets = np.asarray(self.offsets, dtype=np.float64).reshape(-1, 3)
        values = np.asarray(self.values, dtype=np.float64)
        ends = np.asarray(self.end_site_offsets, dtype=np.float64).reshape(-1, 3)
        width = sum(len(c) for c in self.channels)
        problems = []
        if len(self.parents) != num or len(self.channels) != num or len(offsets) != num:
            problems.append(
                f"{num} names, {len(self.parents)} parents, {len(self.channels)} channel "
                f"lists and {len(offsets)} offsets"
            )
        if any(not -1 <= p < j for j, p in enumerate(self.parents)):
            problems.append("every parent must come before its child (index -1 for a root)")
        if values.ndim != 2 or values.shape[1] != width:
            problems.append(f"values of shape {values.shape}, expected (T, {width})")
        if len(self.end_site_parents) != len(ends):
            problems.append(f"{len(self.end_site_parents)} End Site parents, {len(ends)} offsets")
        if any(ch not in CHANNEL_NAMES for chans in self.channels for ch in chans):
            problems.append(f"channel names must be among {CHANNEL_NAMES}")
        if not self.frame_time > 0:
            problems.append(f"frame time {self.frame_time}, expected > 0")
        if problems:
            raise ValueError(f"{self.source}: inconsistent BVH motion: " + "; ".join(problems))
        object.__setattr__(self, "offsets", offsets)
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "end_site_offsets", ends)

    # -- sizes and names
    @property
    def num_frames(self) -> int:
        return self.values.shape[0]

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def fps(self) -> float:
        """1 / frame_time, rounded to an integer when within 0.01% (files write 1/30 s as
        0.0333333, which would otherwise make 30.00003 fps)."""
        fps = 1.0 / self.frame_time
        return float(round(fps)) if abs(fps - round(fps)) <= 1e-4 * fps else fps

    @property
    def end_site_names(self) -> tuple[str, ...]:
        """One name per End Site, "<parent>_end" ("Head_end"), usable in joint maps."""
        names, taken = [], set(self.joint_names)
        for parent in self.end_site_parents:
            name = f"{self.joint_names[parent]}_end"
            while name in taken:
                name += "_site"
            taken.add(name)
            names.append(name)
        return tuple(names)

    def index(self, name: str) -> int:
        """Index of a joint by name (KeyError listing the joints when absent)."""
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise KeyError(
                f"{self.source}: no joint {name!r}; joints: {list(self.joint_names)}"
            ) from None

    # -- local transforms
    @functools.cached_property
    def _columns(self) -> tuple[int, ...]:
        """First column in `values` of each joint's channels."""
        return tuple(np.cumsum([0] + [len(c) for c in self.channels[:-1]]).tolist())

    @functools.cached_property
    def local_translations(self) -> np.ndarray:
        """(T, J, 3): the OFFSETs, with any position channels in their place."""
        out = np.broadcast_to(self.offsets, (self.num_frames, self.num_joints, 3)).copy()
        for j, (start, chans) in enumerate(zip(self._columns, self.channels)):
            for k, name in enumerate(chans):
                if name.endswith("position"):
                    out[:, j, "XYZ".index(name[0])] = self.values[:, start + k]
        return out

    @functools.cached_property
    def local_rotations(self) -> np.ndarray:
        """(T, J, 3, 3): each joint's rotation channels as a matrix (identity if it has none)."""
        out = np.broadcast_to(np.eye(3), (self.num_frames, self.num_joints, 3, 3)).copy()
        groups: dict[str, list[tuple[int, list[int]]]] = {}
        for j, (start, chans) in enumerate(zip(self._columns, self.channels)):
            cols = [start + k for k, name in enumerate(chans) if name.endswith("rotation")]
            if cols:
                order = "".join(chans[c - start][0] for c in cols)
                groups.setdefault(order, []).append((j, cols))
        for order, members in groups.items():  # one call per distinct Euler order
            joints = [j for j, _ in members]
            cols = np.array([c for _, c in members])  # (Jg, n)
            angles = np.radians(self.values[:, cols])  # (T, Jg, n)
            out[:, joints] = euler_to_matrix(angles, order)
        return out

    @property
    def local_quaternions(self) -> np.ndarray:
        """(T, J, 4) unit quaternions (w, x, y, z) of `local_rotations`."""
        return matrix_to_quat(self.local_rotations)

    # -- global transforms
    @functools.cached_property
    def _global(self) -> tuple[np.ndarray, np.ndarray]:
        return tree_forward_kinematics(self.parents, self.local_translations, self.local_rotations)

    @property
    def positions(self) -> np.ndarray:
        """(T, J, 3) global joint positions."""
        return self._global[0]

    @property
    def global_rotations(self) -> np.ndarray:
        """(T, J, 3, 3) global joint rotations."""
        return self._global[1]

    @property
    def end_positions(self) -> np.ndarray:
        """(T, E, 3) global End Site positions."""
        return end_site_positions(
            self.positions, self.global_rotations, self.end_site_parents, self.end_site_offsets
        )


def tree_forward_kinematics(
    parents, local_translations: np.ndarray, local_rotations: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Global positions and rotations of a joint tree, all frames at once.

    Args:
        parents: (J,) parent indices, each parent before its child, -1 for roots.
        local_translations: (T, J, 3) translation of each joint in its parent's frame.
        local_rotations: (T, J, 3, 3) rotation of each joint relative to its parent.
    Returns:
        positions (T, J, 3) and global rotations (T, J, 3, 3).
    """
    pos = np.empty(local_translations.shape, dtype=np.float64)
    rot = np.empty(local_rotations.shape, dtype=np.float64)
    for j, p in enumerate(parents):
        if p < 0:
            pos[:, j] = local_translations[:, j]
            rot[:, j] = local_rotations[:, j]
        else:
            pos[:, j] = pos[:, p] + np.einsum("tab,tb->ta", rot[:, p], local_translations[:, j])
            rot[:, j] = rot[:, p] @ local_rotations[:, j]
    return pos, rot


def end_site_positions(positions, global_rotations, end_site_parents, end_site_offsets):
    """(T, E, 3) End Site positions from their parents' global positions and rotations."""
    if not len(end_site_parents):
        return np.zeros((positions.shape[0], 0, 3))
    idx = list(end_site_parents)
    return positions[:, idx] + np.einsum("teab,eb->tea", global_rotations[:, idx], end_site_offsets)


# --- reading -------------------------------------------------------------------------------------
class _Tokens:
    """Whitespace tokens of the HIERARCHY text, each with its 1-based line number."""

    def __init__(self, text: str, source: str):
        self.items = [
            (tok, n) for n, line in enumerate(text.splitlines(), start=1) for tok in line.split()
        ]
        self.pos = 0
        self.source = source
        self.last_line = max(1, text.count("\n") + 1)

    def error(self, expected: str, line: int | None = None, got: str | None = None):
        if line is None:
            line = self.items[self.pos][1] if self.pos < len(self.items) else self.last_line
        if got is None:
            got = repr(self.items[self.pos][0]) if self.pos < len(self.items) else "the MOTION line"
        return MotionFileError(f"{self.source}: line {line}: expected {expected}, got {got}")

    def peek(self) -> str | None:
        return self.items[self.pos][0] if self.pos < len(self.items) else None

    def next(self, expected: str) -> tuple[str, int]:
        if self.pos >= len(self.items):
            raise self.error(expected)
        self.pos += 1
        return self.items[self.pos - 1]

    def keyword(self, word: str) -> int:
        tok, line = self.next(repr(word))
        if tok.upper() != word.upper():
            self.pos -= 1
            raise self.error(repr(word))
        return line

    def rest_of_line(self, line: int) -> list[str]:
        out = []
        while self.pos < len(self.items) and self.items[self.pos][1] == line:
            out.append(self.items[self.pos][0])
            self.pos += 1
        return out

    def number(self, what: str) -> float:
        tok, line = self.next(what)
        try:
            value = float(tok)
        except ValueError:
            value = float("nan")
        if not np.isfinite(value):
            raise self.error(what, line, repr(tok))
        return value


def _parse_hierarchy(tokens: _Tokens):
    names, parents, offsets, channels = [], [], [], []
    end_parents, end_offsets = [], []

    def offset() -> list[float]:
        tokens.keyword("OFFSET")
        return [tokens.number(f"a number (OFFSET {axis})") for axis in "xyz"]

    def joint(parent: int, line: int) -> None:
        name_tokens = tokens.rest_of_line(line)
        if name_tokens and name_tokens[-1] == "{":
            name_tokens.pop()
            tokens.pos -= 1
        if not name_tokens:
            raise tokens.error("a joint name", line, "nothing")
        name = " ".join(name_tokens)
        if name in names:
            raise tokens.error("a joint name not used before", line, repr(name))
        tokens.keyword("{")
        index = len(names)
        names.append(name)
        parents.append(parent)
        offsets.append(offset())
        tokens.keyword("CHANNELS")
        count_tok, count_line = tokens.next("a channel count")
        if not count_tok.isdigit() or int(count_tok) > 6:
            raise tokens.error("a channel count from 0 to 6", count_line, repr(count_tok))
        chans = []
        for _ in range(int(count_tok)):
            tok, tok_line = tokens.next("a channel name")
            canon = _CHANNEL_LOOKUP.get(tok.lower())
            if canon is None:
                raise tokens.error(
                    f"a channel name (one of {', '.join(CHANNEL_NAMES)})", tok_line, repr(tok)
                )
            if canon in chans:
                raise tokens.error(f"each channel once for joint {name!r}", tok_line, repr(tok))
            chans.append(canon)
        channels.append(tuple(chans))
        while True:
            tok, tok_line = tokens.next("'JOINT', 'End Site' or '}'")
            upper = tok.upper()
            if upper == "JOINT":
                joint(index, tok_line)
            elif upper == "END":
                tokens.rest_of_line(tok_line)  # "Site"
                tokens.keyword("{")
                end_parents.append(index)
                end_offsets.append(offset())
                tokens.keyword("}")
            elif tok == "}":
                return
            else:
                tokens.pos -= 1
                raise tokens.error("'JOINT', 'End Site' or '}'")

    tokens.keyword("HIERARCHY")
    while tokens.peek() is not None and tokens.peek().upper() == "ROOT":
        _, line = tokens.next("'ROOT'")
        joint(-1, line)
    if not names:
        raise tokens.error("'ROOT'")
    if tokens.peek() is not None:
        raise tokens.error("'ROOT' or 'MOTION'")
    return names, parents, offsets, channels, end_parents, end_offsets


_MOTION_RE = re.compile(rb"^[ \t]*MOTION[ \t]*\r?$", re.MULTILINE)
_FRAMES_RE = re.compile(rb"[ \t]*Frames[ \t]*:[ \t]*(\S*)[ \t]*\r?\n")
_FRAME_TIME_RE = re.compile(rb"[ \t]*Frame[ \t]+Time[ \t]*:[ \t]*(\S*)[ \t]*\r?(\n|$)")


_BLANK_LINES_RE = re.compile(rb"(?:[ \t]*\r?\n)*")


def _skip_blank_lines(data: bytes, pos: int) -> int:
    return _BLANK_LINES_RE.match(data, pos).end()


def parse_bvh(data: bytes | str, *, scale: float = 1.0, source: str = "<string>") -> BvhMotion:
    """Parse BVH text. See `read_bvh`; `source` names the text in error messages."""
    if isinstance(data, str):
        data = data.encode("utf-8")
    if not scale > 0:
        raise ValueError(f"scale must be > 0, got {scale}")
    m = _MOTION_RE.search(data)
    if m is None:
        if b"HIERARCHY" not in data[:1000]:
            raise MotionFileError(
                f"{source}: not a BVH file: expected 'HIERARCHY' at the start and a MOTION section"
            )
        raise MotionFileError(
            f"{source}: missing MOTION section: expected a line 'MOTION' after "
            "the HIERARCHY (the file may be truncated)"
        )
    try:
        header = data[: m.start()].decode("utf-8")
    except UnicodeDecodeError:
        header = data[: m.start()].decode("latin-1")
    names, parents, offsets, channels, end_parents, end_offsets = _parse_hierarchy(
        _Tokens(header, source)
    )
    line_of = lambda pos: data.count(b"\n", 0, pos) + 1  # noqa: E731 (1-based line at a byte)

    pos = _skip_blank_lines(data, m.end() + 1)
    fm = _FRAMES_RE.match(data, pos)
    if fm is None or not fm.group(1).isdigit():
        raise MotionFileError(
            f"{source}: line {line_of(pos)}: expected 'Frames: <count>' after MOTION"
        )
    num_frames = int(fm.group(1))
    pos = fm.end()
    tm = _FRAME_TIME_RE.match(data, pos)
    frame_time = None
    if tm is not None:
        try:
            frame_time = float(tm.group(1))
        except ValueError:
            pass
    if frame_time is None or not (np.isfinite(frame_time) and frame_time > 0):
        raise MotionFileError(
            f"{source}: line {line_of(pos)}: expected 'Frame Time: <seconds>' "
            "with a positive number"
        )
    if not MIN_FRAME_TIME_S <= frame_time <= MAX_FRAME_TIME_S:
        raise MotionFileError(
            f"{source}: line {line_of(pos)}: Frame Time {frame_time:g} s "
            f"({1 / frame_time:.3g} fps); expected {MIN_FRAME_TIME_S:g} to "
            f"{MAX_FRAME_TIME_S:g} s per frame ({1 / MAX_FRAME_TIME_S:g} to "
            f"{1 / MIN_FRAME_TIME_S:g} fps)"
        )
    body_start = tm.end()
    width = sum(len(c) for c in channels)
    values = _parse_frames(data, body_start, num_frames, width, names, channels, source, line_of)
    scale_cols = [
        i
        for i, name in enumerate(c for chans in channels for c in chans)
        if name.endswith("position")
    ]
    if scale != 1.0:
        values[:, scale_cols] *= scale
    return BvhMotion(
        joint_names=tuple(names),
        parents=tuple(parents),
        offsets=np.asarray(offsets, dtype=np.float64).reshape(-1, 3) * scale,
        channels=tuple(channels),
        values=values,
        frame_time=frame_time,
        end_site_parents=tuple(end_parents),
        end_site_offsets=np.asarray(end_offsets, dtype=np.float64).reshape(-1, 3) * scale,
        source=source,
    )


def _parse_frames(data, start, num_frames, width, names, channels, source, line_of) -> np.ndarray:
    """(num_frames, width) values of the frame lines from byte `start` on."""
    body = data[start:]
    if (num_frames == 0 or width == 0) and not body.strip():
        return np.zeros((num_frames, width))
    values = None
    if width > 0:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # "input contained no data": reported below
                values = np.loadtxt(io.BytesIO(body), dtype=np.float64, comments=None, ndmin=2)
        except ValueError:
            values = None
    ok = (
        values is not None
        and values.shape == (num_frames, width)
        and bool(np.isfinite(values).all())
    )
    if ok:
        return values
    # Something is wrong: find the first bad line in Python (only on this error path).
    labels = [f"{name} {ch}" for name, chans in zip(names, channels) for ch in chans]
    first_line = line_of(start)
    found = 0
    for n, line in enumerate(body.decode("utf-8", "replace").splitlines(), start=first_line):
        toks = line.split()
        if not toks:
            continue
        found += 1
        if found > num_frames:
            raise MotionFileError(
                f"{source}: line {n}: more frame lines than the {num_frames} declared in "
                f"'Frames:'; expected the end of the file"
            )
        if len(toks) != width:
            hint = " (the file may be truncated)" if found == num_frames else ""
            raise MotionFileError(
                f"{source}: line {n}: frame {found} has {len(toks)} values, expected {width} "
                f"(one per channel declared in the HIERARCHY){hint}"
            )
        for k, tok in enumerate(toks):
            try:
                ok = np.isfinite(float(tok))
            except ValueError:
                ok = False
            if not ok:
                raise MotionFileError(
                    f"{source}: line {n}: value {k + 1} ({labels[k]}) is {tok!r}, expected a "
                    "finite number"
                )
    if found < num_frames:
        raise MotionFileError(
            f"{source}: line {line_of(len(data))}: the file ends after {found} frame lines, "
            f"expected {num_frames} as declared in 'Frames:' (the file may be truncated)"
        )
    raise MotionFileError(f"{source}: could not read the frame lines")  # pragma: no cover


def read_bvh(path: str | os.PathLike, *, scale: float = 1.0) -> BvhMotion:
    """Read a BVH file.

    Args:
        path: the file.
        scale: multiplies every OFFSET and position channel (e.g. 0.01 for centimetres to
            metres). Rotations are unaffected.
    Returns:
        A `BvhMotion`; `.positions` gives the (T, J, 3) global joint positions.
    Raises:
        MotionFileError: the file is missing or malformed (the message names the file, the line
            and what was expected).
    """
    path = Path(path)
    if not path.is_file():
        raise MotionFileError(f"{path}: no such file")
    return parse_bvh(path.read_bytes(), scale=scale, source=str(path))


# --- writing -------------------------------------------------------------------------------------
def _hierarchy_order(parents) -> list[int]:
    """Depth-first order in which the joints appear in the file (children in index order)."""
    children = {j: [c for c, p in enumerate(parents) if p == j] for j in range(-1, len(parents))}
    order: list[int] = []
    stack = list(reversed(children[-1]))
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children[j]))
    return order


def _clean(values: np.ndarray) -> np.ndarray:
    """Values that print as -0.000000 print as 0.000000."""
    values = np.asarray(values, dtype=np.float64)
    return np.where(np.abs(values) < 5e-7, 0.0, values)


def _fmt(values) -> str:
    return " ".join(f"{v:.6f}" for v in _clean(values))


def format_bvh(motion: BvhMotion) -> str:
    """The text of a BVH file for `motion` (numbers with 6 decimals)."""
    parents = motion.parents
    order = _hierarchy_order(parents)
    ends: dict[int, list[int]] = {}
    for e, p in enumerate(motion.end_site_parents):
        ends.setdefault(p, []).append(e)
    lines = ["HIERARCHY"]

    def emit(j: int, depth: int) -> None:
        pad = "\t" * depth
        lines.append(f"{pad}{'ROOT' if parents[j] < 0 else 'JOINT'} {motion.joint_names[j]}")
        lines.append(pad + "{")
        lines.append(f"{pad}\tOFFSET {_fmt(motion.offsets[j])}")
        lines.append(f"{pad}\tCHANNELS {len(motion.channels[j])} {' '.join(motion.channels[j])}")
        for c in (c for c, p in enumerate(parents) if p == j):
            emit(c, depth + 1)
        for e in ends.get(j, []):
            offset = _fmt(motion.end_site_offsets[e])
            lines.extend(
                (f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\tOFFSET {offset}", f"{pad}\t}}")
            )
        lines.append(pad + "}")

    for root in (j for j in order if parents[j] < 0):
        emit(root, 0)
    cols = [motion._columns[j] + k for j in order for k in range(len(motion.channels[j]))]
    lines += ["MOTION", f"Frames: {motion.num_frames}", f"Frame Time: {motion.frame_time:.8g}"]
    buf = io.StringIO()
    if motion.values.size:
        np.savetxt(buf, _clean(motion.values[:, cols]), fmt="%.6f", delimiter=" ")
    return "\n".join(lines) + "\n" + buf.getvalue()


#: Rest-pose direction of each t2m bone in the written BVH: the fitted skeleton's
#: (`dcmotion.motion.fit.T2M_REST_DIRECTIONS`, a T-pose facing +Z; NaN rows take the motion's).
T2M_BVH_REST_DIRECTIONS = T2M_REST_DIRECTIONS

#: End Sites of the written BVH, in the leaf joint's frame (metres): the top of the head, the
#: hands beyond the wrists and the toes beyond the t2m "foot" joints (the balls of the feet).
T2M_BVH_END_SITES = {
    "head": (0.0, 0.12, 0.0),
    "left_wrist": (0.08, 0.0, 0.0),
    "right_wrist": (-0.08, 0.0, 0.0),
    "left_foot": (0.0, 0.0, 0.05),
    "right_foot": (0.0, 0.0, 0.05),
}

# Euler order of the joints with several children (heading first, then pitch, then roll).
_MULTI_CHILD_ORDER = "YXZ"
# For a bone along an axis, the cyclic Euler order with that axis in the middle: the bones'
# rotations are swings with little twist, so the middle angle stays far from gimbal lock (below
# 70° for swings up to 150°; with the bone axis first or last it reaches 90° at a 90° swing).
_BONE_AXIS_ORDER = {0: "ZXY", 1: "XYZ", 2: "YZX"}


def _as_t2m_joints(motion) -> np.ndarray:
    """(T, 22, 3) float64 joints from joints or (T, 263) HumanML3D features."""
    if hasattr(motion, "detach"):
        motion = motion.detach().cpu().numpy()
    arr = np.asarray(motion)
    dim = feature_layout(T2M).dim
    if arr.ndim == 2 and arr.shape[-1] == dim:
        arr = features_to_joints(arr.astype(np.float64), T2M)
    if arr.ndim != 3 or arr.shape[1:] != (T2M.num_joints, 3):
        raise MotionShapeError(
            f"expected t2m joints (T, {T2M.num_joints}, 3) or HumanML3D features (T, {dim}), "
            f"got shape {arr.shape}"
        )
    if arr.shape[0] < 1 or not np.isfinite(arr).all():
        raise MotionShapeError(f"motion of shape {arr.shape}: expected >= 1 frame, all finite")
    return arr.astype(np.float64)


def t2m_to_bvh(
    motion, *, fps: float | None = None, bone_lengths: str = "target", contacts=None
) -> BvhMotion:
    """A 22-joint BVH motion of the rigid t2m skeleton fitted to a motion.

    The file is in metres, Y up, with the t2m joint names; the root (pelvis) has 6 channels and
    every other joint 3 rotation channels. Skeleton, rotations and root path are those of
    `dcmotion.motion.fit.fit_skeleton` (the same rigid motion every other writer uses), so
    reading the file back gives `fit_skeleton(motion).joints` (to about 1e-6 m, the 6 decimals
    of the text), and for rigid joints such as HumanML3D's the input joints themselves.

    Rest pose: the fitted skeleton's offsets (target bone lengths, a T-pose facing +Z) standing
    on y = 0. Leaves (head, wrists, feet) have no rotation of their own; End Sites
    (`T2M_BVH_END_SITES`) mark the top of the head, the hands and the toes. Euler angles: per
    joint an order with the bone axis in the middle, made continuous over time
    (`unwrap_euler`), so a turn through 180° shows no 360° spin in Blender.

    Args:
        motion: a `RigidMotion`, or (T, 22, 3) joints in metres or (T, 263) HumanML3D features
            (fitted with `fit_skeleton`, the features' contact channels pinning planted feet);
            numpy or torch.
        fps: frames per second; default the motion's (20 for t2m).
        bone_lengths: for arrays: "target" (the t2m target skeleton) or "mean" (the motion's
            mean lengths, for joints that do not have the target lengths).
        contacts: for joints: optional (T, 4) foot contact channels (see `fit_skeleton`).
    Returns:
        A `BvhMotion` (write it with `write_bvh`).
    """
    skel = T2M
    if isinstance(motion, RigidMotion):
        rigid = motion
    else:
        check_positions(_as_t2m_joints(motion), "motion", MotionShapeError)  # finite, within 10 km
        rigid = fit_skeleton(motion, contacts, fps=fps, bone_lengths=bone_lengths)
    fps = float(rigid.fps if fps is None else fps)
    if not 1 / MAX_FRAME_TIME_S <= fps <= 1 / MIN_FRAME_TIME_S:
        raise ValueError(
            f"fps {fps:g}: expected {1 / MAX_FRAME_TIME_S:g} to "
            f"{1 / MIN_FRAME_TIME_S:g} frames per second"
        )
    num, parents = skel.num_joints, skel.parents
    idx = skel.index
    children = [[c for c in range(num) if parents[c] == j] for j in range(num)]
    offsets = rigid.offsets
    local = rigid.local_rotations
    order = _hierarchy_order(parents)

    end_names = [n for n in skel.joint_names if n in T2M_BVH_END_SITES]
    end_offsets = np.array([T2M_BVH_END_SITES[n] for n in end_names], dtype=np.float64)
    euler_orders = []
    for j in range(num):
        if len(children[j]) >= 2:
            euler_orders.append(_MULTI_CHILD_ORDER)
            continue
        if children[j]:
            bone = offsets[children[j][0]]
        else:
            bone = end_offsets[end_names.index(skel.joint_names[j])]
        euler_orders.append(_BONE_AXIS_ORDER[int(np.argmax(np.abs(bone)))])

    # rest height so that the rest pose stands on y = 0 (only the rest pose uses it: the root's
    # position channels replace its OFFSET)
    root_offset = np.array([0.0, -rigid.rest_positions[:, 1].min(), 0.0])

    # assemble in file (depth-first) order
    new_index = {j: k for k, j in enumerate(order)}
    euler = np.stack([matrix_to_euler(local[:, j], euler_orders[j]) for j in range(num)], axis=1)
    euler = np.degrees(unwrap_euler(euler, dim=0))  # (T, J, 3), continuous in time
    columns, chans = [], []
    for j in order:
        angles = euler[:, j]
        rot_names = tuple(f"{axis}rotation" for axis in euler_orders[j])
        if parents[j] < 0:
            columns += [rigid.root_translation, angles]
            chans.append(("Xposition", "Yposition", "Zposition", *rot_names))
        else:
            columns.append(angles)
            chans.append(rot_names)
    file_offsets = offsets[order]
    file_offsets[new_index[skel.root]] = root_offset
    return BvhMotion(
        joint_names=tuple(skel.joint_names[j] for j in order),
        parents=tuple(new_index[parents[j]] if parents[j] >= 0 else -1 for j in order),
        offsets=file_offsets,
        channels=tuple(chans),
        values=np.concatenate(columns, axis=-1),
        frame_time=1.0 / fps,
        end_site_parents=tuple(new_index[idx(n)] for n in end_names),
        end_site_offsets=end_offsets,
        source="<t2m motion>",
    )


def write_bvh(path: str | os.PathLike, motion, *, fps: float | None = None, contacts=None) -> None:
    """Write a BVH file atomically.

    Args:
        path: destination.
        motion: a `BvhMotion`, a `RigidMotion`, or t2m joints (T, 22, 3) / HumanML3D features
            (T, 263), which are converted with `t2m_to_bvh` (see there for the skeleton and
            rotations).
        fps: for arrays only: frames per second (default 20, the t2m rate).
        contacts: for joints only: (T, 4) foot contact channels (see `fit_skeleton`).
    """
    if isinstance(motion, BvhMotion):
        if fps is not None:
            raise ValueError("fps applies to joint/feature arrays; a BvhMotion has its frame_time")
    else:
        motion = t2m_to_bvh(motion, fps=fps, contacts=contacts)
    atomic_write_text(path, format_bvh(motion))
