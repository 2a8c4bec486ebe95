"""The web demo's 3D viewer: a three.js page, shipped in the package, that plays one GLB.

The page and its scripts are package data (`dcmotion/assets/viewer/`: viewer.html, viewer.js,
and three.min.js: three.js's core, GLTFLoader and OrbitControls, built by
tools/vendor_three.sh, MIT licence in THREE_LICENSE). Gradio serves them, and the request
folders that hold each motion's `.glb`, through its file route (`/gradio_api/file=PATH`, for the
folders given to `gr.set_static_paths`); the demo shows the page in an iframe. Nothing comes
from another host.
"""

from __future__ import annotations

import html
import os
from pathlib import Path
from urllib.parse import quote

from dcmotion.app.assets import bundled

__all__ = ["viewer_dir", "viewer_html", "VIEWER_HEIGHT_PX"]

#: The iframe's height in CSS pixels (the page fits its canvas to it).
VIEWER_HEIGHT_PX = 460


def viewer_dir() -> Path | None:
    """The viewer's files (assets/viewer), if this installation ships them."""
    return bundled("viewer")


def viewer_html(glb: str | os.PathLike | None) -> str:
    """HTML for the demo page: the viewer playing the GLB file `glb` (a path the server
    serves), or waiting for one (None). The iframe's URL is relative to the demo page, so a
    demo mounted under a sub-path works too."""
    folder = viewer_dir()
    if folder is None:
        return "<p>This installation has no 3D viewer (assets/viewer); see the GIF below.</p>"
    src = "gradio_api/file=" + quote(str(folder / "viewer.html"))
    if glb is not None:
        src += "?glb=" + quote(str(Path(glb).resolve()), safe="")
    return (
        f'<iframe src="{html.escape(src)}" title="3D viewer" '
        f'style="width:100%;height:{VIEWER_HEIGHT_PX}px;border:0;display:block"></iframe>'
    )
