"""The JSON record written beside every motion, by `dcmotion generate` / `edit` and the demo.

One builder, so a record from the command line and one downloaded from the web demo carry the
same fields: what was asked (text, settings), what came out (frames, seconds, fps, skeleton),
and what made it (the model and the sha256 of every stage's weights).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["motion_record", "generation_record", "edit_record", "plain"]


def plain(value):
    """JSON-ready copy (numpy scalars and arrays to Python)."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def motion_record(
    text: str,
    frames: int,
    fps: float,
    skeleton: str,
    settings: dict,
    model,
    hashes: dict[str, str],
    **fields: Any,
) -> dict[str, Any]:
    """The fields every record has, then `fields` (timings, tokens, edit details)."""
    return {
        "text": text,
        "frames": int(frames),
        "seconds": int(frames) / fps,
        "fps": fps,
        "skeleton": skeleton,
        "settings": plain(settings),
        "model": str(model),
        "hashes": hashes,
        **fields,
    }


def generation_record(
    text: str, result, model, hashes: dict[str, str], total_s: float, index: int = 0
) -> dict[str, Any]:
    """The record of sample `index` of a `MotionBatch`: its sample number among the prompt's
    samples, the tokens, and timings per stage in seconds (of the whole batch, whose size is
    `batch_size`: each sample draws from its own random stream, so the batch changes no motion)."""
    settings = dict(result.settings)
    if "samples" in settings:  # the batch's list -> this sample's index
        settings["sample"] = settings.pop("samples")[index]
    return motion_record(
        text,
        result.lengths[index],
        result.fps,
        result.skeleton,
        settings,
        model,
        hashes,
        timings_s={
            **{k: round(v, 4) for k, v in result.timings.items()},
            "total": round(total_s, 4),
        },
        batch_size=len(result.lengths),
        tokens=None if result.tokens is None else result.tokens[index].tolist(),
    )


def edit_record(
    text: str, result, skeleton: str, model, hashes: dict[str, str], **fields: Any
) -> dict[str, Any]:
    """The record of an `EditResult`: its generated segments and how many frames were kept."""
    return motion_record(
        text,
        result.joints.shape[0],
        result.fps,
        skeleton,
        getattr(result, "settings", {}),
        model,
        hashes,
        segments=plain(getattr(result, "segments", [])),
        kept_frames=int(np.asarray(result.kept).sum()),
        **fields,
    )
