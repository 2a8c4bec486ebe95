"""Editing and composing motions with a text-to-motion pipeline: time ranges, continuation,
in-betweening, the upper body, and sequences of actions.

The paper's structural tokens are global (each of the N tokens reads the whole clip, see
docs/tokenizer.md), so a time range cannot be edited by re-masking the tokens that cover it, as
MoMask and MMM do with their temporal tokens. Editing here works on joint positions instead, for
any tokenizer (the `cpu` preset's temporal tokens included), in three steps, all of them measured
in tests/test_editing.py:

1. Generate K candidates for the text (one batch, seeds fixed by `seed`), a little longer than the
   gap to fill.
2. For every candidate and every start offset inside it, place the window on the kept motion: a
   rotation about +Y and a horizontal translation put its first frame on the last kept frame
   before the gap (root position and facing); when the gap has a kept frame after it too, a
   correction that grows smoothly from 0 to 1 along the window (a smoothstep of the time, so it
   adds no velocity at either end) turns and moves the window so its last frame lands on that
   frame's root and facing. The (candidate, offset) whose seams fit best (pose, velocity, and
   how much correction it needs) is kept.
3. Blend the remaining difference at each seam: a per-joint offset that starts at the
   difference in position and in velocity between the kept frame and the window and fades to
   zero over `blend` seconds (a cubic Hermite curve, the inertialization idea of Bollo, GDC
   2018) is added to the window, so the motion is continuous in position and velocity at the
   seams.

Frames outside the edited ranges are the source's own frames, untouched. The blend zones lie
inside the edited ranges. Results are joint positions in the source's frame (metres, Y up); the
HumanML3D features of the result are computed from them (`joints_to_features`, HumanML3D's
processing: T - 1 frames, canonical placement).

The upper body (`upper_body=True`): the legs, the pelvis and the root trajectory are the
source's, exactly; the spine, neck, head, collars and arms are a generated motion's, expressed
relative to its pelvis and facing and re-attached to the source's pelvis and facing frame by
frame (bone lengths kept: every upper-body joint keeps its position relative to the pelvis). The
candidate whose legs move most like the source's is taken, so the arms swing with the steps.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dcmotion.motion.skeleton import get_skeleton

__all__ = [
    "EditError",
    "EditResult",
    "edit",
    "inbetween",
    "compose",
    "load_source",
    "parse_range",
    "seconds_to_frames",
    "UPPER_BODY_JOINTS",
]


def upper_body_joints(skeleton: str = "t2m") -> tuple[int, ...]:
    """The joints above the pelvis: every descendant of the root's child that leads to the
    shoulders (for t2m: spine1-3, neck, head, collars, shoulders, elbows, wrists)."""
    skel = get_skeleton(skeleton)
    parents = skel.parents

    def ancestors(j: int) -> list[int]:
        out = []
        while j != skel.root:
            out.append(j)
            j = parents[j]
        return out

    spine = ancestors(skel.face_joints[2])[-1]  # the root's child on the way to a shoulder
    return tuple(j for j in range(len(parents)) if spine in ancestors(j))


UPPER_BODY_JOINTS = upper_body_joints("t2m")


_T2M = get_skeleton("t2m")
ROOT = _T2M.root
DEFAULT_CANDIDATES = 8
DEFAULT_BLEND_S = 0.5  # seconds of pose blending inside the edited range, at each seam
SEARCH_SLACK = 12  # extra generated frames, so the window's start can be chosen


class EditError(ValueError):
    """A bad edit request (ranges, sources, durations): the message names the value."""


@dataclass
class EditResult:
    """An edited or composed motion.

    joints: (T, 22, 3) float32 positions in metres, Y up, in the source's placement.
    features: (T - 1, 263) float32 HumanML3D features of `joints` (de-normalised).
    fps: frames per second; text: the prompt(s).
    kept: (T,) bool, True where the frame is the source's own.
    segments: one dict per generated span: start/end frame in the result, the text, the chosen
        candidate and start offset, seam costs.
    """

    joints: np.ndarray
    features: np.ndarray
    fps: float
    text: str
    kept: np.ndarray
    segments: list[dict] = field(default_factory=list)
    settings: dict = field(default_factory=dict)


# -- small geometry ---------------------------------------------------------------------------
def _heading(joints: np.ndarray) -> np.ndarray:
    """Facing angle about +Y (radians; 0 = +Z, positive towards +X) of t2m joints (..., J, 3),
    from the skeleton's hips and shoulders as `dcmotion.motion.kinematics.facing_direction`."""
    a, b, c, d = _T2M.face_joints
    across = (joints[..., a, :] - joints[..., b, :]) + (joints[..., c, :] - joints[..., d, :])
    # forward = +Y x across = (across_z, 0, -across_x)
    return np.arctan2(across[..., 2], -across[..., 0])


def _rot_y(angle) -> np.ndarray:
    """(...,) angles -> (..., 3, 3) rotations about +Y (x' = cos x + sin z, z' = -sin x + cos z)."""
    c, s = np.cos(angle), np.sin(angle)
    o, z = np.ones_like(c), np.zeros_like(c)
    return np.stack(
        [np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2
    )


def _turn(joints: np.ndarray, angle, pivot: np.ndarray) -> np.ndarray:
    """Rotate (..., J, 3) about the vertical axis through pivot (..., 3) by angle (...,)."""
    pivot = np.asarray(pivot)[..., None, :] * np.array([1.0, 0.0, 1.0])
    rot = _rot_y(np.asarray(angle, dtype=np.float64))
    return np.einsum("...ij,...kj->...ki", rot, joints - pivot) + pivot


def _wrap(angle):
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _local(pose: np.ndarray) -> np.ndarray:
    """(..., J, 3) -> positions relative to the root's ground point, facing +Z."""
    root = pose[..., ROOT, :] * np.array([1.0, 0.0, 1.0])
    return _turn(pose - root[..., None, :], -_heading(pose), np.zeros(3))


# -- placing a generated window between kept frames -------------------------------------------
def _place(
    ext: np.ndarray, i0: int, i1: int, start: np.ndarray | None, end: np.ndarray | None
) -> tuple[np.ndarray, float]:
    """Move frames (m, J, 3) so that frame i0 sits on `start` (J, 3) and frame i1 on `end` (root
    ground position and facing); frames outside [i0, i1] move with their neighbour. Returns the
    moved frames and the correction it needed (metres + radians per second, as a cost)."""
    m = ext.shape[0]
    w = ext.astype(np.float64)
    correction = 0.0
    if start is not None:
        w = _turn(w, _wrap(_heading(start) - _heading(w[i0])), w[i0, ROOT])
        w = w + (start[ROOT] - w[i0, ROOT]) * np.array([1.0, 0.0, 1.0])
        if end is not None:
            u = _smoothstep((np.arange(m) - i0) / max(i1 - i0, 1))  # 0 at i0 .. 1 at i1
            dh = _wrap(_heading(end) - _heading(w[i1]))
            w = _turn(w, u * dh, np.broadcast_to(w[i0, ROOT], (m, 3)))
            dx = (end[ROOT] - w[i1, ROOT]) * np.array([1.0, 0.0, 1.0])
            w = w + u[:, None, None] * dx
            correction = float(np.linalg.norm(dx) + abs(dh)) / max((i1 - i0 + 1) / 20.0, 0.1)
    elif end is not None:
        w = _turn(w, _wrap(_heading(end) - _heading(w[i1])), w[i1, ROOT])
        w = w + (end[ROOT] - w[i1, ROOT]) * np.array([1.0, 0.0, 1.0])
    return w, correction


def _hermite_fade(n: int, width: int, x0: np.ndarray, v0: np.ndarray | None) -> np.ndarray:
    """(n, J, 3) offsets o(k) with o(0) = x0, o'(0) = v0 (per frame), o = o' = 0 from k = width
    on: a cubic Hermite curve (an inertialization-style blend, after Bollo, GDC 2018)."""
    k = np.arange(n, dtype=np.float64)
    u = np.clip(k / max(width, 1), 0.0, 1.0)
    h00 = 2 * u**3 - 3 * u**2 + 1
    out = h00[:, None, None] * x0[None]
    if v0 is not None:
        h10 = u**3 - 2 * u**2 + u
        out = out + (h10 * max(width, 1))[:, None, None] * v0[None]
    return out


@dataclass
class _Seams:
    """The kept frames on either side of a generated span and their velocities (m/frame):
    start_vel = start - the kept frame before it; end_vel = the kept frame after end - end."""

    start: np.ndarray | None = None
    end: np.ndarray | None = None
    start_vel: np.ndarray | None = None
    end_vel: np.ndarray | None = None


def _fit(
    candidates: np.ndarray, n: int, seams: _Seams, width: int, stride: int = 2
) -> tuple[np.ndarray, dict]:
    """Choose candidate and start offset for an n-frame window whose first/last frames are the
    seams' kept frames, place it and blend it: (K, L, J, 3) -> (n, J, 3) and what was chosen.

    Velocities are compared like for like: the window's start velocity is its first frame minus
    the candidate's frame before it (as `start_vel`), its end velocity the candidate's frame
    after it minus its last (as `end_vel`)."""
    s = seams
    start_local = None if s.start is None else _local(s.start)  # the same for every window
    end_local = None if s.end is None else _local(s.end)
    best = None
    for k, cand in enumerate(candidates):
        length = cand.shape[0]
        for offset in range(0, length - n + 1, stride):
            lo, hi = max(offset - 1, 0), min(offset + n + 1, length)
            i0 = offset - lo
            ext, correction = _place(cand[lo:hi], i0, i0 + n - 1, s.start, s.end)
            win = ext[i0 : i0 + n]
            v0 = win[0] - ext[i0 - 1] if i0 > 0 else win[1] - win[0]
            v1 = ext[i0 + n] - win[-1] if i0 + n < len(ext) else win[-1] - win[-2]
            cost = 0.1 * correction
            if s.start is not None:
                cost += float(np.linalg.norm(_local(win[0]) - start_local, axis=-1).mean())
                if s.start_vel is not None:
                    cost += 10 * float(np.linalg.norm(v0 - s.start_vel, axis=-1).mean())
            if s.end is not None:
                cost += float(np.linalg.norm(_local(win[-1]) - end_local, axis=-1).mean())
                if s.end_vel is not None:
                    cost += 10 * float(np.linalg.norm(v1 - s.end_vel, axis=-1).mean())
            if best is None or cost < best[0]:
                best = (cost, k, offset, win, v0, v1, correction)
    if best is None:
        raise EditError(f"candidates of {candidates.shape[1]} frames cannot fill {n} frames")
    cost, k, offset, win, v0, v1, correction = best
    # blend: offsets that start at the seam's position and velocity difference, fade to zero
    out = win.copy()
    width = max(1, min(width, n - 1))
    if s.start is not None:
        dv = None if s.start_vel is None else s.start_vel - v0
        out += _hermite_fade(n, width, s.start - win[0], dv)
    if s.end is not None:
        dv = None if s.end_vel is None else -(s.end_vel - v1)  # time runs backwards from the end
        out += _hermite_fade(n, width, s.end - win[-1], dv)[::-1]
    return out, {
        "candidate": k,
        "offset": offset,
        "seam_cost": round(cost, 6),
        "correction": round(correction, 6),
    }


# -- generation -------------------------------------------------------------------------------
def _generate(
    pipe, text: str, frames: int, count: int, seed: int, sampling: dict, extra: int = 0
) -> np.ndarray:
    """(count, L, J, 3) candidates of L >= frames frames, `extra` more when the model's range
    allows (room to choose the window's start); L a multiple of `pipe.frame_unit` in the model's
    range."""
    lo, hi = pipe.length_range
    unit = pipe.frame_unit
    length = int(math.ceil(max(frames + extra, lo) / unit)) * unit
    if length > hi:
        if frames > hi:
            raise EditError(
                f"a span of {frames} frames ({frames / pipe.fps:.2f} s) is longer "
                f"than the model generates ({hi} frames, {hi / pipe.fps:.1f} s); "
                "split it into shorter ranges"
            )
        length = hi
    out = pipe([text] * count, [length] * count, seed=seed, **sampling)
    return np.stack([np.asarray(j, dtype=np.float64) for j in out.joints])


def _check_text(text: str) -> str:
    if not isinstance(text, str) or not text.strip():
        raise EditError("the prompt is empty; give the text the new motion should follow")
    return text


def _finish(
    pipe, joints: np.ndarray, kept: np.ndarray, text: str, segments, settings
) -> EditResult:
    from dcmotion.motion import joints_to_features

    joints = joints.astype(np.float32)
    features = joints_to_features(joints.astype(np.float64), pipe.skeleton, fix_heading_wrap=True)
    return EditResult(
        joints=joints,
        features=np.asarray(features, dtype=np.float32),
        fps=pipe.fps,
        text=text,
        kept=kept,
        segments=segments,
        settings=settings,
    )


def seconds_to_frames(seconds: float, fps: float) -> int:
    return int(round(float(seconds) * fps))


def parse_range(text: str) -> tuple[float, float]:
    """'1.5-3.0' -> (1.5, 3.0) seconds."""
    parts = str(text).split("-")
    try:
        if len(parts) != 2:
            raise ValueError
        a, b = float(parts[0]), float(parts[1])
    except ValueError:
        raise EditError(f"range {text!r}: expected START-END in seconds, e.g. 1.5-3.0") from None
    return a, b


def _check_source(source, skeleton: str = "t2m", name: str = "source") -> np.ndarray:
    from dcmotion.io import limits
    from dcmotion.motion.skeleton import get_skeleton

    joints = np.asarray(source, dtype=np.float64)
    num_joints = get_skeleton(skeleton).num_joints
    if joints.ndim != 3 or joints.shape[1:] != (num_joints, 3):
        raise EditError(
            f"{name}: expected {skeleton} joints of shape (T, {num_joints}, 3), got {joints.shape}"
        )
    if joints.shape[0] < 2:
        raise EditError(f"{name}: {joints.shape[0]} frame(s); expected at least 2")
    if not np.isfinite(joints).all():
        bad = int(np.argwhere(~np.isfinite(joints))[0][0])
        raise EditError(f"{name}: NaN or infinite positions (first at frame {bad})")
    limits.check_frames(joints.shape[0], name, EditError, get_skeleton(skeleton).fps)
    limits.check_positions(joints * get_skeleton(skeleton).unit_scale, name, EditError)
    return joints


# -- the edits --------------------------------------------------------------------------------
def edit(
    pipe,
    source,
    text: str,
    *,
    regenerate=(),
    prefix: float | None = None,
    suffix: float | None = None,
    upper_body: bool = False,
    seconds: float | None = None,
    seed: int = 0,
    candidates: int = DEFAULT_CANDIDATES,
    blend: float = DEFAULT_BLEND_S,
    **sampling,
) -> EditResult:
    """Edit a motion with a text; exactly one of the modes:

    Args:
        pipe: a `TextToMotion` pipeline on the t2m skeleton.
        source: (T, 22, 3) joint positions in metres (`load_source` reads files).
        text: what the new parts do.
        regenerate: [(start_s, end_s), ...] time ranges in seconds, non-overlapping, inside the
            source: new motion for the text there, the source kept outside.
        prefix: keep the first `prefix` seconds, generate the rest (continuation).
        suffix: keep the last `suffix` seconds, generate what leads into them.
        upper_body: regenerate spine, arms and head; legs and root trajectory stay.
        seconds: total duration of the result for prefix/suffix (default: the source's).
        seed: the same seed gives the same edit. candidates: K generated per span.
        blend: seconds of blending inside the edited span at each seam.
        sampling: passed to the pipeline (guidance, steps, diffusion_steps, ...).
    """
    text = _check_text(text)
    src = _check_source(source)
    fps = pipe.fps
    modes = [bool(regenerate), prefix is not None, suffix is not None, bool(upper_body)]
    if sum(modes) != 1:
        raise EditError("choose one edit: regenerate ranges, prefix, suffix or upper body")
    if candidates < 1:
        raise EditError(f"candidates must be at least 1, got {candidates}")
    if blend < 0:
        raise EditError(f"blend must be >= 0 seconds, got {blend}")
    width = seconds_to_frames(blend, fps)
    settings = {"seed": seed, "candidates": candidates, "blend_s": blend, **sampling}
    T = src.shape[0]
    if upper_body:
        return _upper_body(pipe, src, text, seed, candidates, sampling, settings)
    if regenerate:
        spans = _check_ranges(regenerate, T, fps)
        settings["regenerate"] = [[a / fps, b / fps] for a, b in spans]
        out, kept, segments = src.copy(), np.ones(T, bool), []
        for i, (a, b) in enumerate(spans):
            start = src[a - 1] if a > 0 else None
            end = src[b] if b < T else None
            # the window includes the kept frames on either side (its seams)
            n = (b - a) + (start is not None) + (end is not None)
            cands = _generate(pipe, text, n, candidates, seed + i, sampling, SEARCH_SLACK)
            seams = _Seams(
                start,
                end,
                None if start is None or a < 2 else src[a - 1] - src[a - 2],
                None if end is None or b + 1 >= T else src[b + 1] - src[b],
            )
            window, info = _fit(cands, n, seams, width)
            lo = 1 if start is not None else 0
            out[a:b] = window[lo : lo + (b - a)]
            kept[a:b] = False
            segments.append({"start": a, "end": b, "text": text, **info})
        return _finish(pipe, out, kept, text, segments, settings)
    total = T if seconds is None else seconds_to_frames(seconds, fps)
    keep_s = prefix if prefix is not None else suffix
    keep = seconds_to_frames(keep_s, fps)
    which = "prefix" if prefix is not None else "suffix"
    if not 1 <= keep < total or keep > T:
        raise EditError(
            f"--{which} {keep_s} s ({keep} frames) must be more than 0 and less than "
            f"the result ({total} frames) and at most the source "
            f"({T} frames, {T / fps:.2f} s)"
        )
    settings[which] = keep_s
    gap = total - keep
    n = gap + 1
    cands = _generate(pipe, text, n, candidates, seed, sampling, SEARCH_SLACK)
    if prefix is not None:
        start = src[keep - 1]
        seams = _Seams(start=start, start_vel=src[keep - 1] - src[keep - 2] if keep >= 2 else None)
        window, info = _fit(cands, n, seams, width)
        out = np.concatenate([src[:keep], window[1:]])
        kept = np.r_[np.ones(keep, bool), np.zeros(gap, bool)]
        seg = {"start": keep, "end": total}
    else:
        tail = src[T - keep :]
        end = tail[0]
        seams = _Seams(end=end, end_vel=tail[1] - tail[0] if keep >= 2 else None)
        window, info = _fit(cands, n, seams, width)
        out = np.concatenate([window[:-1], tail])
        kept = np.r_[np.zeros(gap, bool), np.ones(keep, bool)]
        seg = {"start": 0, "end": gap}
    return _finish(pipe, out, kept, text, [{**seg, "text": text, **info}], settings)


def _check_ranges(ranges, frames: int, fps: float) -> list[tuple[int, int]]:
    duration = frames / fps
    spans = []
    for r in ranges:
        a_s, b_s = parse_range(r) if isinstance(r, str) else (float(r[0]), float(r[1]))
        if not (math.isfinite(a_s) and math.isfinite(b_s)) or b_s <= a_s:
            raise EditError(f"range {a_s:g}-{b_s:g} s is empty; expected START < END")
        if a_s < 0 or b_s > duration + 0.5 / fps:
            raise EditError(
                f"range {a_s:g}-{b_s:g} s is outside the source (0-{duration:.2f} s, "
                f"{frames} frames at {fps:g} fps)"
            )
        a, b = seconds_to_frames(a_s, fps), min(seconds_to_frames(b_s, fps), frames)
        if b - a < 2:
            raise EditError(f"range {a_s:g}-{b_s:g} s covers fewer than 2 frames")
        if a == 0 and b == frames:
            raise EditError(f"range {a_s:g}-{b_s:g} s covers the whole source; generate instead")
        spans.append((a, b))
    spans.sort()
    for (a0, b0), (a1, b1) in zip(spans, spans[1:]):
        if a1 <= b0:  # a kept frame between them is each one's seam
            raise EditError(
                f"ranges {a0 / fps:g}-{b0 / fps:g} s and {a1 / fps:g}-{b1 / fps:g} s "
                "overlap or touch; merge them or leave a gap"
            )
    return spans


def _upper_body(pipe, src, text, seed, candidates, sampling, settings) -> EditResult:
    T = src.shape[0]
    cands = _generate(pipe, text, T, candidates, seed, sampling)[:, :T]
    if cands.shape[1] < T:
        raise EditError(f"the source has {T} frames; the model generates at most {cands.shape[1]}")
    legs = [j for j in range(src.shape[1]) if j not in UPPER_BODY_JOINTS and j != ROOT]
    src_local = _local(src)
    costs = [
        float(np.linalg.norm(_local(c)[:, legs] - src_local[:, legs], axis=-1).mean())
        for c in cands
    ]
    k = int(np.argmin(costs))
    cand = cands[k]
    upper = list(UPPER_BODY_JOINTS)
    # the candidate's upper body relative to its pelvis, in its own facing frame, re-attached
    # to the source's pelvis and facing
    rel = _turn(cand[:, upper] - cand[:, ROOT : ROOT + 1], -_heading(cand), np.zeros((T, 3)))
    out = src.copy()
    out[:, upper] = _turn(rel, _heading(src), np.zeros((T, 3))) + src[:, ROOT : ROOT + 1]
    kept = np.zeros(T, bool)
    settings = {**settings, "upper_body": True}
    seg = {
        "start": 0,
        "end": T,
        "text": text,
        "candidate": k,
        "leg_cost": round(costs[k], 4),
        "joints": "upper body",
    }
    return _finish(pipe, out, kept, text, [seg], settings)


def inbetween(
    pipe,
    a,
    b,
    text: str,
    seconds: float,
    *,
    seed: int = 0,
    candidates: int = DEFAULT_CANDIDATES,
    blend: float = DEFAULT_BLEND_S,
    **sampling,
) -> EditResult:
    """Motion from the last frame of `a` to the first frame of `b` (both (T, 22, 3), in one
    world frame) lasting `seconds`; the result is a[:-1], the in-between (its first frame is
    a[-1], its last b[0]), then b[1:]."""
    text = _check_text(text)
    a = _check_source(a, name="A")
    b = _check_source(b, name="B")
    fps = pipe.fps
    n = seconds_to_frames(seconds, fps)
    if n < 3:
        raise EditError(
            f"--seconds {seconds}: the in-between needs at least 3 frames ({3 / fps:.2f} s)"
        )
    cands = _generate(pipe, text, n, candidates, seed, sampling, SEARCH_SLACK)
    seams = _Seams(a[-1], b[0], a[-1] - a[-2], b[1] - b[0])
    window, info = _fit(cands, n, seams, seconds_to_frames(blend, fps))
    out = np.concatenate([a[:-1], window, b[1:]])
    kept = np.r_[np.ones(len(a) - 1, bool), np.zeros(n, bool), np.ones(len(b) - 1, bool)]
    seg = {"start": len(a) - 1, "end": len(a) - 1 + n, "text": text, **info}
    settings = {
        "seed": seed,
        "candidates": candidates,
        "blend_s": blend,
        "seconds": seconds,
        **sampling,
    }
    return _finish(pipe, out, kept, text, [seg], settings)


def compose(
    pipe,
    texts: list[str],
    seconds: list[float],
    *,
    seed: int = 0,
    candidates: int = DEFAULT_CANDIDATES,
    blend: float = DEFAULT_BLEND_S,
    **sampling,
) -> EditResult:
    """One continuous motion of several actions: action i lasts seconds[i]; each one starts
    from the last frame of the one before (placed and blended as for a continuation)."""
    texts = [_check_text(t) for t in texts]
    if not texts:
        raise EditError("give at least one action")
    if len(seconds) != len(texts):
        raise EditError(
            f"{len(texts)} actions but {len(seconds)} durations; give one duration per action"
        )
    fps = pipe.fps
    lo, hi = pipe.length_range
    frames = [seconds_to_frames(s, fps) for s in seconds]
    for i, (t, s, f) in enumerate(zip(texts, seconds, frames)):
        # an action after the first also generates the frame it starts from
        top = hi if i == 0 else hi - 1
        if f < 4 or f > top:
            raise EditError(
                f"{t!r}: {s} s ({f} frames) is outside 0.2-{top / fps:.2f} s "
                f"(action {i + 1}; the model generates at most {hi} frames)"
            )
    width = seconds_to_frames(blend, fps)
    first = _generate(pipe, texts[0], frames[0], 1, seed, sampling)[0]
    out = first[: frames[0]]
    segments = [{"start": 0, "end": frames[0], "text": texts[0], "candidate": 0, "offset": 0}]
    for i in range(1, len(texts)):
        n = frames[i] + 1
        cands = _generate(pipe, texts[i], n, candidates, seed + i, sampling, SEARCH_SLACK)
        start = out[-1]
        window, info = _fit(cands, n, _Seams(start=start, start_vel=out[-1] - out[-2]), width)
        segments.append({"start": len(out), "end": len(out) + frames[i], "text": texts[i], **info})
        out = np.concatenate([out, window[1:]])
    settings = {
        "seed": seed,
        "candidates": candidates,
        "blend_s": blend,
        "seconds": list(seconds),
        **sampling,
    }
    return _finish(pipe, out, np.zeros(len(out), bool), " / ".join(texts), segments, settings)


# -- sources ----------------------------------------------------------------------------------
def load_source(path: str | os.PathLike, skeleton: str = "t2m") -> np.ndarray:
    """A motion file as (T, 22, 3) joint positions in metres: features `.npy` (T, 263, not
    normalised) or joints `.npy` (T, 22, 3), read by the one motion loader
    (`dcmotion.io.render.load_joints`), or a `.bvh` on the t2m skeleton at 20 fps (what
    `dcmotion generate` writes)."""
    from dcmotion.io import limits
    from dcmotion.io.files import MotionFileError
    from dcmotion.io.render import load_joints
    from dcmotion.motion.skeleton import get_skeleton

    path = Path(path)
    skel = get_skeleton(skeleton)
    if not path.is_file():
        raise EditError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix in (".npy", ".bvh"):  # from the file's size, before it is read
        limits.check_file_size(path, EditError)
    if suffix == ".npy":
        try:  # the header first: frames within limits, a real dtype, the bytes really there
            joints, _ = load_joints(path, skel)
        except MotionFileError as exc:
            raise EditError(str(exc)) from None
        return _check_source(joints, skeleton, str(path))
    if suffix == ".bvh":
        from dcmotion.io.bvh import read_bvh
        from dcmotion.io.retarget import resample_positions

        try:
            bvh = read_bvh(path)
        except Exception as exc:  # noqa: BLE001 - the parser's message names the line
            raise EditError(f"{path}: not a readable BVH file ({exc})") from None
        # before resampling, whose memory grows with the duration
        limits.check_frames(
            round(bvh.num_frames * bvh.frame_time * skel.fps), path, EditError, skel.fps
        )
        missing = [n for n in skel.joint_names if n not in bvh.joint_names]
        if missing:
            raise EditError(
                f"{path}: not on the {skeleton} skeleton (no joint {missing[0]!r}; "
                f"expected the {len(skel.joint_names)} joints dcmotion writes); "
                "convert other skeletons with `dcmotion prepare bvh`"
            )
        positions, _ = resample_positions(bvh, skel.fps)
        idx = [bvh.joint_names.index(n) for n in skel.joint_names]
        return _check_source(positions[:, idx], skeleton, str(path))
    raise EditError(f"{path}: unknown motion file type {suffix!r}; expected .npy or .bvh")
