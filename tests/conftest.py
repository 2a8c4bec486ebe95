"""Shared fixtures: paths to the real reference data and synthetic motions with known answers."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
HUMANML3D_REF = SHARED_DATA / "humanml3d-reference"
BANDAI_NAMCO = SHARED_DATA / "bandai-namco"


def pytest_configure(config) -> None:
    """Under pytest-xdist (`make test` runs one worker per core) each worker computes on one
    torch thread: workers of torch's default (a thread per core) would oversubscribe the cores,
    which slows torch down many times over (docs/performance.md, "Threads on a busy machine")."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        torch.set_num_threads(1)


def free_port() -> int:
    """A free TCP port on localhost, for the process group of multi-process (DDP) tests."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a module's tests: tiny models run fastest on one, and the suite
    does not fight other jobs for the cores (`pytestmark = pytest.mark.usefixtures(...)`)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def bundled_pipeline():
    """The bundled model as a `TextToMotion`; skips where the installation has none."""
    from dcmotion.app.assets import default_model
    from dcmotion.pipelines import TextToMotion

    model = default_model()
    if model is None:
        pytest.skip("this installation has no bundled model (src/dcmotion/assets/model)")
    return TextToMotion.from_pretrained(model)


def require(path: Path) -> Path:
    """Skip the calling test, naming the path, when a file from ../shared is absent."""
    if not path.exists():
        pytest.skip(f"needs {path} (the shared data folder beside the repository)")
    return path


@pytest.fixture
def reference_motion() -> dict[str, np.ndarray]:
    """HumanML3D clip 000000 ("a man kicks something or someone with his left leg")."""
    feats = require(HUMANML3D_REF / "new_joint_vecs" / "000000.npy")
    joints = require(HUMANML3D_REF / "new_joints" / "000000.npy")
    return {"features": np.load(feats), "joints": np.load(joints)}


def synthetic_motion(
    skeleton: str = "t2m",
    frames: int = 60,
    seed: int = 0,
    turn_degrees: float = 90.0,
    speed: float = 1.2,
    amplitude: float = 0.6,
) -> np.ndarray:
    """A smooth, plausible-looking motion with exactly the target bone lengths.

    Local rotations are sums of slow sinusoids (radians up to `amplitude`), the root walks
    forward at `speed` (m/s for t2m) while its heading turns by `turn_degrees` in total.
    Returns (frames, J, 3) positions in the skeleton's units.
    """
    from dcmotion.motion import get_skeleton
    from dcmotion.motion.kinematics import forward_kinematics
    from dcmotion.motion.rotation import axis_angle_to_quat, qmul, yaw_quat

    skel = get_skeleton(skeleton)
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / skel.fps
    j = skel.num_joints
    freq = rng.uniform(0.2, 1.5, size=(j, 3))
    phase = rng.uniform(0, 2 * np.pi, size=(j, 3))
    amp = rng.uniform(0, amplitude, size=(j, 3))
    aa = amp[None] * np.sin(2 * np.pi * freq[None] * t[:, None, None] + phase[None])
    local = axis_angle_to_quat(aa)  # (T, J, 4)
    heading = np.deg2rad(turn_degrees) * t / max(t[-1], 1e-9)
    local[:, 0] = qmul(yaw_quat(heading), local[:, 0])
    height = skel.target_bone_lengths[list(skel.leg_joints)].sum() * 1.1
    step = speed * skel.unit_scale**-1 / skel.fps
    root = np.zeros((frames, 3))
    root[:, 0] = np.cumsum(np.sin(heading) * step)
    root[:, 2] = np.cumsum(np.cos(heading) * step)
    root[:, 1] = height + 0.02 * height * np.sin(2 * np.pi * 1.7 * t)
    joints = forward_kinematics(
        torch.from_numpy(local), torch.from_numpy(root), skel, skel.target_offsets
    ).numpy()
    return joints


def assert_written_features(written: np.ndarray, model: np.ndarray, atol: float = 0.0) -> None:
    """A written features file (T, 263) against the model's features: every channel equal but
    the four contact channels, which may only drop a "planted" label (they say where the
    written feet stand, `dcmotion.io.outputs`)."""
    from dcmotion.motion import feature_layout

    contact = feature_layout("t2m")["foot_contact"]
    others = np.ones(written.shape[1], bool)
    others[contact] = False
    np.testing.assert_allclose(written[:, others], model[:, others], rtol=0, atol=atol)
    assert not ((written[:, contact] > 0.5) & ~(model[:, contact] > 0.5)).any()
