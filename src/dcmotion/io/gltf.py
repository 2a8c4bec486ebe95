"""glTF 2.0 binary (.glb) files of t2m motions: a skinned body on the fitted rigid skeleton.

What a written file holds (glTF 2.0 specification, Khronos, sections "Skins", "Animations",
"Binary glTF Layout"):

- nodes 0..21: the 22 t2m joints, named as in the BVH files (`pelvis`, `left_hip`, ...), in a
  tree with each joint's rest offset as its translation (metres, Y up, the rest pose a T-pose
  facing +Z with the figure's left on +X, standing on y = 0);
- node 22 `body`: a low-poly body mesh skinned to those joints: a capsule per bone (and a head,
  hands, feet, a pelvis and a chest), every vertex bound to the one joint whose rotation moves
  its bone (weight 1), in three primitives with materials for the left side, the right side and
  the middle (blue, red, grey, as in the GIF), `inverseBindMatrices` the inverse rest
  transforms;
- one animation `motion`: the root's translation and every joint's rotation at each frame
  (times t / fps, LINEAR interpolation, unit quaternions kept in one hemisphere from frame to
  frame so interpolation takes the short way).

The motion is `dcmotion.motion.fit.fit_skeleton`'s rigid motion, the same one the BVH and the
joints `.npy` hold: every joint of the animated skeleton is where `RigidMotion.joints` puts it.

The container is written with numpy and `json` (about 100 lines): a GLB is a 12-byte header,
a JSON chunk and one binary chunk, and every array here is a plain little-endian float32 /
uint8 / uint16 block, so a library (pygltflib) would add a dependency without removing any of
the work of laying out the accessors. Checked with Khronos glTF-Validator (0 errors, 0
warnings) and Blender 3.4's importer.
"""

from __future__ import annotations

import json
import os
import struct

import numpy as np

from dcmotion.io.files import MotionFileError, atomic_write_bytes
from dcmotion.motion.fit import RigidMotion, fit_skeleton

__all__ = ["MATERIALS", "accessor_array", "body_mesh", "glb_bytes", "read_glb", "write_glb"]

_FLOAT, _UBYTE, _USHORT, _UINT = 5126, 5121, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_GLB_MAGIC, _JSON_CHUNK, _BIN_CHUNK = 0x46546C67, 0x4E4F534A, 0x004E4942

#: Materials of the three primitives: (name, base colour RGBA, linear).
MATERIALS = (
    ("left", (0.16, 0.36, 0.80, 1.0)),
    ("right", (0.80, 0.18, 0.16, 1.0)),
    ("middle", (0.55, 0.55, 0.58, 1.0)),
)

# Body pieces: (from joint, to joint or (joint, end offset in the joint's rest frame), driving
# joint, radius at the start, radius at the end), metres. The driving joint is the one whose
# rotation moves the piece (the bone's parent joint).
_PIECES = (
    ("pelvis", "spine1", "pelvis", 0.11, 0.10),
    ("left_hip", "right_hip", "pelvis", 0.10, 0.10),
    ("spine1", "spine2", "spine1", 0.10, 0.10),
    ("spine2", "spine3", "spine2", 0.10, 0.11),
    ("left_collar", "right_collar", "spine3", 0.085, 0.085),
    ("spine3", "neck", "spine3", 0.09, 0.05),
    ("neck", "head", "neck", 0.045, 0.05),
    ("head", ("head", (0.0, 0.10, 0.01)), "head", 0.095, 0.085),
    ("left_hip", "left_knee", "left_hip", 0.075, 0.055),
    ("right_hip", "right_knee", "right_hip", 0.075, 0.055),
    ("left_knee", "left_ankle", "left_knee", 0.05, 0.04),
    ("right_knee", "right_ankle", "right_knee", 0.05, 0.04),
    ("left_ankle", "left_foot", "left_ankle", 0.04, 0.035),
    ("right_ankle", "right_foot", "right_ankle", 0.04, 0.035),
    ("left_foot", ("left_foot", (0.0, 0.0, 0.05)), "left_foot", 0.035, 0.03),
    ("right_foot", ("right_foot", (0.0, 0.0, 0.05)), "right_foot", 0.035, 0.03),
    ("left_collar", "left_shoulder", "left_collar", 0.05, 0.05),
    ("right_collar", "right_shoulder", "right_collar", 0.05, 0.05),
    ("left_shoulder", "left_elbow", "left_shoulder", 0.045, 0.038),
    ("right_shoulder", "right_elbow", "right_shoulder", 0.045, 0.038),
    ("left_elbow", "left_wrist", "left_elbow", 0.036, 0.03),
    ("right_elbow", "right_wrist", "right_elbow", 0.036, 0.03),
    ("left_wrist", ("left_wrist", (0.08, 0.0, 0.0)), "left_wrist", 0.032, 0.028),
    ("right_wrist", ("right_wrist", (-0.08, 0.0, 0.0)), "right_wrist", 0.032, 0.028),
)


# --- the body ------------------------------------------------------------------------------------
def _capsule(
    a: np.ndarray, b: np.ndarray, ra: float, rb: float, around: int = 10, cap_rings: int = 3
):
    """Vertices (V, 3), normals (V, 3) and triangles (F, 3) of a tapered capsule a -> b."""
    axis = b - a
    length = float(np.linalg.norm(axis))
    axis = axis / length if length > 1e-9 else np.array([0.0, 1.0, 0.0])
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    # rings from the pole at a (polar angle pi) to the pole at b (0), equators duplicated at
    # both ends of the cylinder
    polar_a = np.linspace(np.pi, np.pi / 2, cap_rings + 1)[1:]  # without the pole
    polar_b = np.linspace(np.pi / 2, 0.0, cap_rings + 1)[:-1]
    rings = [(a, ra, t) for t in polar_a] + [(b, rb, t) for t in polar_b]
    phi = np.linspace(0.0, 2 * np.pi, around, endpoint=False)
    ring_dirs = np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v  # (around, 3)
    verts, norms = [a - ra * axis], [-axis]
    for centre, radius, theta in rings:
        n = np.sin(theta) * ring_dirs + np.cos(theta) * axis
        verts.extend(centre + radius * n)
        norms.extend(n)
    verts.append(b + rb * axis)
    norms.append(axis)
    verts, norms = np.array(verts), np.array(norms)
    tris = []
    nr = len(rings)
    ring = lambda r, k: 1 + r * around + (k % around)  # noqa: E731
    for k in range(around):
        tris.append((0, ring(0, k + 1), ring(0, k)))
        for r in range(nr - 1):
            tris.append((ring(r, k), ring(r, k + 1), ring(r + 1, k + 1)))
            tris.append((ring(r, k), ring(r + 1, k + 1), ring(r + 1, k)))
        tris.append((len(verts) - 1, ring(nr - 1, k), ring(nr - 1, k + 1)))
    tris = np.array(tris)
    # counter-clockwise seen from outside (glTF front faces): flip any triangle that is not
    face_n = np.cross(verts[tris[:, 1]] - verts[tris[:, 0]], verts[tris[:, 2]] - verts[tris[:, 0]])
    inward = (face_n * norms[tris].sum(1)).sum(-1) < 0
    tris[inward] = tris[inward][:, ::-1]
    return verts, norms, tris


def body_mesh(rest_positions: np.ndarray, joint_names) -> dict[str, np.ndarray]:
    """The low-poly body in the rest pose, skinned rigidly to the joints.

    Args:
        rest_positions: (J, 3) joint positions of the rest pose (metres, rest rotations the
            identity, so end offsets are in world axes).
        joint_names: (J,) names (the t2m joints).
    Returns:
        positions (V, 3) float32, normals (V, 3) float32, joints (V,) int (the driving joint of
        each vertex) and, per material in `MATERIALS` order, triangles (F_m, 3) int under the
        keys "triangles_left", "triangles_right", "triangles_middle".
    """
    index = {n: i for i, n in enumerate(joint_names)}
    positions, normals, joints = [], [], []
    triangles = {name: [] for name, _ in MATERIALS}
    count = 0
    for start, end, driver, ra, rb in _PIECES:
        a = rest_positions[index[start]]
        if isinstance(end, tuple):
            b = rest_positions[index[end[0]]] + np.asarray(end[1])
        else:
            b = rest_positions[index[end]]
        verts, norms, tris = _capsule(a, b, ra, rb)
        side = driver.split("_")[0] if driver.startswith(("left_", "right_")) else "middle"
        positions.append(verts)
        normals.append(norms)
        joints.append(np.full(len(verts), index[driver]))
        triangles[side].append(tris + count)
        count += len(verts)
    out = {
        "positions": np.concatenate(positions).astype(np.float32),
        "normals": np.concatenate(normals).astype(np.float32),
        "joints": np.concatenate(joints),
    }
    for name, _ in MATERIALS:
        out[f"triangles_{name}"] = np.concatenate(triangles[name])
    return out


# --- the file ------------------------------------------------------------------------------------
class _Builder:
    """Accumulates buffer views and accessors of one binary buffer."""

    def __init__(self) -> None:
        self.blob = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(
        self,
        array: np.ndarray,
        kind: str,
        component: int,
        *,
        target: int | None = None,
        minmax: bool = False,
    ) -> int:
        dtype = {_FLOAT: "<f4", _UBYTE: "u1", _USHORT: "<u2", _UINT: "<u4"}[component]
        data = np.ascontiguousarray(array, dtype=dtype)
        while len(self.blob) % 4:
            self.blob.append(0)
        view = {"buffer": 0, "byteOffset": len(self.blob), "byteLength": data.nbytes}
        if target is not None:
            view["target"] = target
        self.blob.extend(data.tobytes())
        self.views.append(view)
        width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}[kind]
        flat = data.reshape(-1, width)
        accessor = {
            "bufferView": len(self.views) - 1,
            "componentType": component,
            "count": len(flat),
            "type": kind,
        }
        if minmax:
            cast = float if component == _FLOAT else int
            accessor["min"] = [cast(x) for x in flat.min(0)]
            accessor["max"] = [cast(x) for x in flat.max(0)]
        self.accessors.append(accessor)
        return len(self.accessors) - 1


def _continuous_quaternions(q: np.ndarray) -> np.ndarray:
    """(T, J, 4) with each frame's sign chosen to be nearest the previous frame's."""
    q = q.copy()
    for t in range(1, len(q)):
        flip = (q[t] * q[t - 1]).sum(-1) < 0
        q[t, flip] = -q[t, flip]
    return q


def glb_bytes(motion, *, fps: float | None = None, contacts=None) -> bytes:
    """The bytes of a .glb file for a t2m motion (module docstring).

    Args:
        motion: a `RigidMotion`, or (T, 22, 3) joints in metres / (T, 263) HumanML3D features
            (fitted with `fit_skeleton`).
        fps: frames per second (default the motion's, 20 for t2m).
        contacts: for joints only: (T, 4) foot contact channels (see `fit_skeleton`).
    Raises:
        MotionShapeError: a motion of another shape, without frames or with NaN/inf.
    """
    rigid = motion if isinstance(motion, RigidMotion) else fit_skeleton(motion, contacts, fps=fps)
    fps = float(rigid.fps if fps is None else fps)
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps}")
    names, parents = rigid.joint_names, rigid.parents
    num = len(names)
    rest = rigid.rest_positions
    lift = np.array([0.0, -rest[:, 1].min(), 0.0])  # the rest pose stands on y = 0
    rest = rest + lift
    build = _Builder()

    mesh = body_mesh(rest, names)
    skin_joints = np.zeros((len(mesh["positions"]), 4), dtype=np.uint8)
    skin_joints[:, 0] = mesh["joints"]
    skin_weights = np.zeros((len(mesh["positions"]), 4), dtype=np.float32)
    skin_weights[:, 0] = 1.0
    attributes = {
        "POSITION": build.add(mesh["positions"], "VEC3", _FLOAT, target=_ARRAY_BUFFER, minmax=True),
        "NORMAL": build.add(mesh["normals"], "VEC3", _FLOAT, target=_ARRAY_BUFFER),
        "JOINTS_0": build.add(skin_joints, "VEC4", _UBYTE, target=_ARRAY_BUFFER),
        "WEIGHTS_0": build.add(skin_weights, "VEC4", _FLOAT, target=_ARRAY_BUFFER),
    }
    primitives = []
    for m, (name, _) in enumerate(MATERIALS):
        tris = mesh[f"triangles_{name}"].reshape(-1)
        indices = build.add(tris, "SCALAR", _USHORT, target=_ELEMENT_ARRAY_BUFFER)
        primitives.append({"attributes": attributes, "indices": indices, "material": m, "mode": 4})

    # inverse bind matrices: the rest transforms are pure translations (rest rotations are
    # the identity); glTF matrices are column-major
    ibm = np.broadcast_to(np.eye(4, dtype=np.float32), (num, 4, 4)).copy()
    ibm[:, :3, 3] = -rest
    ibm_acc = build.add(np.swapaxes(ibm, 1, 2), "MAT4", _FLOAT)

    times = np.arange(rigid.num_frames, dtype=np.float64) / fps
    time_acc = build.add(times, "SCALAR", _FLOAT, minmax=True)
    quats = _continuous_quaternions(rigid.local_quaternions)[..., [1, 2, 3, 0]]  # xyzw
    quats = quats / np.linalg.norm(quats, axis=-1, keepdims=True)
    samplers = [
        {
            "input": time_acc,
            "interpolation": "LINEAR",
            "output": build.add(rigid.root_translation, "VEC3", _FLOAT),
        }
    ]
    channels = [{"sampler": 0, "target": {"node": 0, "path": "translation"}}]
    children = [[c for c, p in enumerate(parents) if p == j] for j in range(num)]
    for j in range(num):
        if not children[j] and j != 0:
            continue  # leaves keep the identity
        samplers.append(
            {
                "input": time_acc,
                "interpolation": "LINEAR",
                "output": build.add(quats[:, j], "VEC4", _FLOAT),
            }
        )
        channels.append({"sampler": len(samplers) - 1, "target": {"node": j, "path": "rotation"}})

    nodes = []
    for j in range(num):
        node = {
            "name": names[j],
            "translation": [float(x) for x in (rest[j] if parents[j] < 0 else rigid.offsets[j])],
        }
        if children[j]:
            node["children"] = children[j]
        nodes.append(node)
    nodes.append({"name": "body", "mesh": 0, "skin": 0})
    document = {
        "asset": {
            "version": "2.0",
            "generator": "dcmotion",
            "extras": {"fps": fps, "frames": rigid.num_frames},
        },
        "scene": 0,
        "scenes": [{"name": "motion", "nodes": [0, num]}],
        "nodes": nodes,
        "meshes": [{"name": "body", "primitives": primitives}],
        "materials": [
            {
                "name": name,
                "pbrMetallicRoughness": {
                    "baseColorFactor": list(rgba),
                    "metallicFactor": 0.0,
                    "roughnessFactor": 0.8,
                },
            }
            for name, rgba in MATERIALS
        ],
        "skins": [
            {
                "name": "t2m",
                "joints": list(range(num)),
                "skeleton": 0,
                "inverseBindMatrices": ibm_acc,
            }
        ],
        "animations": [{"name": "motion", "samplers": samplers, "channels": channels}],
        "buffers": [{"byteLength": len(build.blob)}],
        "bufferViews": build.views,
        "accessors": build.accessors,
    }
    return _pack(document, bytes(build.blob))


def _pack(document: dict, blob: bytes) -> bytes:
    text = json.dumps(document, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 4)
    blob += b"\0" * (-len(blob) % 4)
    total = 12 + 8 + len(text) + 8 + len(blob)
    return b"".join(
        (
            struct.pack("<III", _GLB_MAGIC, 2, total),
            struct.pack("<II", len(text), _JSON_CHUNK),
            text,
            struct.pack("<II", len(blob), _BIN_CHUNK),
            blob,
        )
    )


def write_glb(path: str | os.PathLike, motion, *, fps: float | None = None, contacts=None) -> None:
    """Write a .glb file atomically (see `glb_bytes` for the arguments)."""
    atomic_write_bytes(path, glb_bytes(motion, fps=fps, contacts=contacts))


def read_glb(path: str | os.PathLike) -> tuple[dict, bytes]:
    """The JSON document and the binary chunk of a .glb file (for checks and tools).

    Raises:
        MotionFileError: not a GLB 2.0 file, or truncated.
    """
    data = open(path, "rb").read()
    if len(data) < 20 or struct.unpack_from("<I", data)[0] != _GLB_MAGIC:
        raise MotionFileError(f"{path}: not a binary glTF file (expected the 'glTF' magic)")
    _, version, total = struct.unpack_from("<III", data)
    if version != 2 or total != len(data):
        raise MotionFileError(
            f"{path}: glTF version {version}, {len(data)} bytes; expected "
            f"version 2 and {total} bytes"
        )
    pos, document, blob = 12, None, b""
    while pos + 8 <= len(data):
        length, kind = struct.unpack_from("<II", data, pos)
        chunk = data[pos + 8 : pos + 8 + length]
        if kind == _JSON_CHUNK:
            document = json.loads(chunk)
        elif kind == _BIN_CHUNK:
            blob = chunk
        pos += 8 + length
    if document is None:
        raise MotionFileError(f"{path}: no JSON chunk")
    return document, blob


def accessor_array(document: dict, blob: bytes, index: int) -> np.ndarray:
    """Accessor `index` of a document read with `read_glb`, as a numpy array (count, width)."""
    acc = document["accessors"][index]
    view = document["bufferViews"][acc["bufferView"]]
    dtype = {_FLOAT: "<f4", _UBYTE: "u1", _USHORT: "<u2", _UINT: "<u4"}[acc["componentType"]]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    flat = np.frombuffer(blob, dtype=dtype, count=acc["count"] * width, offset=start)
    return flat.reshape(acc["count"], width)
