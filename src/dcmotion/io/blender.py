"""Blender, run headless, as a converter (GLB -> FBX) and as an independent reader of our files.

FBX is a closed format without a maintained Python writer; Blender's own FBX exporter is what
most animators' files come from, so `.fbx` output imports the `.glb` into an empty Blender scene
and exports it again (`blender -b --factory-startup --python-expr ...`). Nothing else here needs
Blender: without it, asking for FBX fails with `BlenderMissing`, which names the program and how
to install it.

`sample_joints` imports a BVH, GLB or FBX with Blender's default importer settings and returns every
bone's head at every frame, converted back to the files' axes (Blender is Z up, the files Y up:
(x, y, z)_file = (x, z, -y)_Blender); the tests use it to check the files as Blender reads them.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from dcmotion.io.files import MotionFileError, atomic_path

__all__ = [
    "BlenderError",
    "BlenderMissing",
    "INSTALL_HINT",
    "find_blender",
    "glb_to_fbx",
    "sample_joints",
]

#: How to get Blender, for error messages.
INSTALL_HINT = (
    "install Blender (Debian/Ubuntu: `apt-get install blender`; other systems: "
    "https://www.blender.org/download/) so that `blender` is on PATH, or set "
    "DCMOTION_BLENDER to its executable"
)


class BlenderError(MotionFileError):
    """Blender failed, or did not finish in time."""


class BlenderMissing(BlenderError):
    """Blender is needed (FBX output) and is not installed."""


def find_blender() -> str | None:
    """The Blender executable: $DCMOTION_BLENDER, else `blender` on PATH; None if neither."""
    env = os.environ.get("DCMOTION_BLENDER")
    if env:
        return env if Path(env).is_file() else None
    return shutil.which("blender")


_PRELUDE = """
import bpy, sys
try:  # Blender 3.4's glTF add-on uses np.bool, which numpy >= 1.24 (Debian 12's) removed
    import numpy
    if not hasattr(numpy, 'bool'):
        numpy.bool = bool
except ImportError:
    pass
args = sys.argv[sys.argv.index('--') + 1:]
bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
fps = float(args[2])
scene.render.fps = max(1, round(fps))
scene.render.fps_base = scene.render.fps / fps
"""

_TO_FBX = (
    _PRELUDE
    + """
bpy.ops.import_scene.gltf(filepath=args[0])
arm = [o for o in scene.objects if o.type == 'ARMATURE'][0]
start, end = arm.animation_data.action.frame_range
scene.frame_start, scene.frame_end = int(start), int(round(end))
bpy.ops.export_scene.fbx(filepath=args[1], bake_anim=True, add_leaf_bones=False,
                         bake_anim_use_all_actions=False, bake_anim_use_nla_strips=False,
                         bake_anim_simplify_factor=0.0)
"""
)

_SAMPLE = (
    _PRELUDE
    + """
import json
if args[0].lower().endswith('.bvh'):
    import builtins
    _open = builtins.open
    # Blender 3.4's BVH importer opens files with mode 'rU', which Python 3.11 (Debian's
    # Blender) no longer accepts; 'r' means the same
    builtins.open = lambda f, mode='r', *a, **k: _open(f, mode.replace('U', ''), *a, **k)
    try:
        bpy.ops.import_anim.bvh(filepath=args[0])
    finally:
        builtins.open = _open
elif args[0].lower().endswith('.fbx'):
    bpy.ops.import_scene.fbx(filepath=args[0])
else:
    bpy.ops.import_scene.gltf(filepath=args[0])
arm = [o for o in scene.objects if o.type == 'ARMATURE'][0]
start, end = arm.animation_data.action.frame_range
frames = []
for i in range(int(round(end - start)) + 1):
    scene.frame_set(int(start) + i)
    frames.append({b.name: [c for c in arm.matrix_world @ b.head] for b in arm.pose.bones})
meshes = [{'name': o.name, 'vertices': len(o.data.vertices),
           'armature_modifier': any(m.type == 'ARMATURE' and m.object == arm for m in o.modifiers),
           'groups': sorted(g.name for g in o.vertex_groups)}
          for o in scene.objects if o.type == 'MESH']
json.dump({'frames': frames, 'meshes': meshes, 'bones': [b.name for b in arm.pose.bones]},
          open(args[1], 'w'))
"""
)


def _run(script: str, args: list[str], what: str, timeout: float) -> None:
    blender = find_blender()
    if blender is None:
        raise BlenderMissing(f"{what} needs Blender, which was not found: {INSTALL_HINT}")
    cmd = [
        blender,
        "-b",
        "--factory-startup",
        "--python-exit-code",
        "1",
        "--python-expr",
        script,
        "--",
        *args,
    ]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise BlenderError(f"{what}: Blender did not finish in {timeout:.0f} s") from None
    if done.returncode != 0:
        tail = "\n".join((done.stdout + done.stderr).strip().splitlines()[-8:])
        raise BlenderError(
            f"{what}: Blender ({blender}) failed with exit code {done.returncode}:\n{tail}"
        )


def glb_to_fbx(
    glb: str | os.PathLike, fbx: str | os.PathLike, fps: float, timeout: float = 300.0
) -> None:
    """Convert a .glb to .fbx with Blender's importer and exporter (written atomically).

    Raises:
        BlenderMissing: no Blender (the message says how to install it).
        BlenderError: Blender failed (its last output lines are in the message).
    """
    with atomic_path(fbx, suffix=".fbx") as tmp:
        _run(_TO_FBX, [str(glb), str(tmp), repr(float(fps))], f"{fbx}", timeout)
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise BlenderError(f"{fbx}: Blender wrote no FBX file")


def sample_joints(path: str | os.PathLike, fps: float, timeout: float = 300.0) -> dict:
    """A BVH, GLB or FBX as Blender's default importer reads it.

    Returns:
        {"frames": per frame {bone name: head [x, y, z] in the file's axes (Y up), metres},
         "meshes": [{"name", "vertices", "armature_modifier", "groups"}], "bones": names}.
    """
    with tempfile.TemporaryDirectory(prefix="dcmotion-blender-") as tmp:
        out = Path(tmp) / "joints.json"
        _run(_SAMPLE, [str(path), str(out), repr(float(fps))], f"{path}", timeout)
        data = json.loads(out.read_text())
    data["frames"] = [
        {name: [x, z, -y] for name, (x, y, z) in frame.items()} for frame in data["frames"]
    ]
    return data
