"""The HumanML3D motion representation: skeletons, rotations, features, normalisation.

Pure tensor code; imports nothing else from dcmotion. Numpy inputs give numpy outputs. The names
below are imported on first use, so that code needing only the skeletons (the renderer, say)
does not import torch.
"""

from __future__ import annotations

import importlib

#: public name -> the module that defines it
_EXPORTS = {
    "HeadingWrapWarning": "dcmotion.motion.features",
    "MotionShapeError": "dcmotion.motion.errors",
    "canonicalize_joints": "dcmotion.motion.features",
    "features_to_joints": "dcmotion.motion.features",
    "features_to_root": "dcmotion.motion.features",
    "heading_wrap_frames": "dcmotion.motion.features",
    "joints_to_features": "dcmotion.motion.features",
    "rigid_features": "dcmotion.motion.features",
    "GROUPS": "dcmotion.motion.layout",
    "FeatureLayout": "dcmotion.motion.layout",
    "feature_layout": "dcmotion.motion.layout",
    "Normalizer": "dcmotion.motion.normalizer",
    "compute_statistics": "dcmotion.motion.normalizer",
    "KIT": "dcmotion.motion.skeleton",
    "SKELETONS": "dcmotion.motion.skeleton",
    "T2M": "dcmotion.motion.skeleton",
    "Skeleton": "dcmotion.motion.skeleton",
    "get_skeleton": "dcmotion.motion.skeleton",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value  # the next lookup is a plain attribute
        return value
    raise AttributeError(f"module 'dcmotion.motion' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
