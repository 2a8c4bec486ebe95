"""Errors of the motion representation (no torch here: importing one costs nothing)."""

from __future__ import annotations

__all__ = ["MotionShapeError"]


class MotionShapeError(ValueError):
    """A motion array of the wrong shape, size or content."""
