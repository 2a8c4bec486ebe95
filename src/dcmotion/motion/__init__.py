"""The HumanML3D motion representation: skeletons, rotations, features, normalisation.

Pure tensor code; imports nothing else from dcmotion. Numpy inputs give numpy outputs.
"""

from dcmotion.motion.features import (
    HeadingWrapWarning,
    MotionShapeError,
    canonicalize_joints,
    features_to_joints,
    features_to_root,
    heading_wrap_frames,
    joints_to_features,
    rigid_features,
)
from dcmotion.motion.layout import GROUPS, FeatureLayout, feature_layout
from dcmotion.motion.normalizer import Normalizer, compute_statistics
from dcmotion.motion.skeleton import KIT, SKELETONS, T2M, Skeleton, get_skeleton

__all__ = [
    "GROUPS",
    "KIT",
    "SKELETONS",
    "T2M",
    "FeatureLayout",
    "HeadingWrapWarning",
    "MotionShapeError",
    "Normalizer",
    "Skeleton",
    "canonicalize_joints",
    "compute_statistics",
    "feature_layout",
    "features_to_joints",
    "features_to_root",
    "get_skeleton",
    "heading_wrap_frames",
    "joints_to_features",
    "rigid_features",
]
