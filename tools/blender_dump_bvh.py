"""Blender check of a written BVH: import with default settings, dump joint positions as JSON.

Usage (Debian: apt-get install blender):
    blender -b --python tools/blender_dump_bvh.py -- clip.bvh out.json

Blender 3.4's importer opens files with mode "rU", which Python 3.11 rejects, so `open` is
wrapped. Compare out.json["frames"] (Blender world space: Z up) with the joints you wrote
(Y up): Blender maps (x, y, z) -> (x, -z, y). Not used by the test suite.
"""

import builtins
import json
import sys

import bpy

_open = builtins.open


def _open_compat(
    file, mode="r", *args, **kwargs
):  # the importer uses mode 'rU' (Python 3.11 rejects it)
    if isinstance(mode, str) and "U" in mode:
        mode = mode.replace("U", "")
    return _open(file, mode, *args, **kwargs)


builtins.open = _open_compat

path, out_path = sys.argv[sys.argv.index("--") + 1 :][:2]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_anim.bvh(filepath=path)
arm = [o for o in bpy.context.scene.objects if o.type == "ARMATURE"][0]
act = arm.animation_data.action
start, end = map(int, act.frame_range)
out = {"frame_range": [start, end], "fps": bpy.context.scene.render.fps, "frames": {}}
for f in range(start, end + 1):
    bpy.context.scene.frame_set(f)
    out["frames"][f] = {pb.name: list(arm.matrix_world @ pb.head) for pb in arm.pose.bones}
out["rest_heads"] = {b.name: list(arm.matrix_world @ b.head_local) for b in arm.data.bones}
out["rest_tails"] = {b.name: list(arm.matrix_world @ b.tail_local) for b in arm.data.bones}
out["rotation_modes"] = {pb.name: pb.rotation_mode for pb in arm.pose.bones}
_open(out_path, "w").write(json.dumps(out))
