"""The files shipped inside the package: the bundled model and evaluator.

`src/dcmotion/assets/model` is a pipeline folder (`dcmotion bundle`), `assets/evaluator` a
`dcmotion train evaluator` run; an installation may ship without them, so every lookup can
answer None.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = [
    "bundled",
    "default_model",
    "default_evaluator",
    "model_or_default",
    "load_model",
    "NO_MODEL",
]

#: What a command without --model says when the installation has no bundled model.
NO_MODEL = (
    "this installation has no bundled model; pass --model RUN (a pipeline folder or a "
    "trained diffusion run)"
)


def bundled(name: str) -> Path | None:
    """src/dcmotion/assets/<name>, if this installation ships it."""
    path = Path(str(resources.files("dcmotion") / "assets" / name))
    return path if path.is_dir() else None


def default_model() -> Path | None:
    """The model shipped with the package, if this installation has one."""
    return bundled("model")


def default_evaluator() -> Path | None:
    """The evaluator shipped with the package, if this installation has one."""
    return bundled("evaluator")


def model_or_default(model: str | Path | None) -> Path:
    """`model`, or the bundled model when None; ValueError (NO_MODEL) when there is none."""
    if model is not None:
        return Path(model)
    found = default_model()
    if found is None:
        raise ValueError(NO_MODEL)
    return found


def load_model(model: str | Path | None):
    """`TextToMotion` for `model` (None: the bundled one, with a hint on how to restore it
    when its files are damaged)."""
    from dcmotion.pipelines import TextToMotion

    path = model_or_default(model)
    try:
        return TextToMotion.from_pretrained(path)
    except ValueError as exc:
        if model is None:  # the bundled model is damaged
            reason = " ".join(str(exc).split())
            raise ValueError(
                f"{reason}; this is the model bundled with dcmotion: restore it with "
                "`git checkout -- src/dcmotion/assets/model` in a clone, or "
                "reinstall dcmotion"
            ) from None
        raise
