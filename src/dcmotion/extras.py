"""Optional dependencies: the parts of dcmotion that need an extra say which one is missing.

pip install dcmotion                 # generate, edit, render, export, train, evaluate
pip install 'dcmotion[demo]'         # + `dcmotion serve` (Gradio)
pip install 'dcmotion[prepare]'      # + `dcmotion prepare` (spaCy and its English model)
"""

from __future__ import annotations

import importlib
from types import ModuleType

__all__ = ["MissingExtraError", "require"]


class MissingExtraError(ImportError):
    """A feature needs an optional dependency that is not installed; names the extra."""


def require(module: str, extra: str, purpose: str, packages: tuple[str, ...] = ()) -> ModuleType:
    """Import `module`, or raise MissingExtraError naming `pip install 'dcmotion[extra]'` when it
    (or one of `packages`, what it imports in turn) is not installed. `purpose`: what needs it."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        missing = (exc.name or "").split(".")[0]
        if missing not in {module.split(".")[0], *packages}:
            raise  # a broken installation of something else: its own message says what
        raise MissingExtraError(
            f"{purpose} needs the Python package {missing!r}, which is not "
            f"installed; install it with: pip install 'dcmotion[{extra}]'"
        ) from None
