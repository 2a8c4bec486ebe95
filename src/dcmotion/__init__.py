"""dcmotion: DC-Motion text-to-motion and the reference HumanML3D representation.

The names a user needs are here, imported on first use (so `import dcmotion` stays cheap):

    from dcmotion import TextToMotion, default_model

    pipe = TextToMotion.from_pretrained(default_model())  # the bundled model
    out = pipe("a person walks forward and turns left.", 80, seed=0)  # 80 frames, 4 s
    out.joints[0]  # (80, 22, 3) joint positions in metres, y up
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

#: public name -> the module that defines it
_EXPORTS = {
    "TextToMotion": "dcmotion.pipelines.text_to_motion",
    "MotionBatch": "dcmotion.pipelines.text_to_motion",
    "PipelineError": "dcmotion.pipelines.folders",
    "edit": "dcmotion.pipelines.editing",
    "inbetween": "dcmotion.pipelines.editing",
    "compose": "dcmotion.pipelines.editing",
    "features_to_joints": "dcmotion.motion",
    "joints_to_features": "dcmotion.motion",
    "default_model": "dcmotion.app.assets",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value  # the next lookup is a plain attribute
        return value
    raise AttributeError(f"module 'dcmotion' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
