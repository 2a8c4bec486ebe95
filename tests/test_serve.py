"""`dcmotion serve`: the web demo around the bundled model, driven over HTTP by gradio_client.

One server for the module (the model loads once, as in `dcmotion serve`); each test talks to it
as a browser session would. Durations are 2 s and generation uses few steps, so each request
takes about a second on two CPU cores.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

os.environ["GRADIO_ANALYTICS_ENABLED"] = "False"
torch = pytest.importorskip("torch")
pytest.importorskip("gradio")
from gradio_client import Client, handle_file  # noqa: E402
from gradio_client.exceptions import AppError  # noqa: E402

from dcmotion.io.bvh import read_bvh  # noqa: E402
from dcmotion.io.outputs import motion_files, motion_stem  # noqa: E402
from tests.conftest import assert_written_features, free_port, synthetic_motion  # noqa: E402
from tests.test_bvh import synthetic_t2m_joints  # noqa: E402

# gradio's queue statistics use pandas options that pandas 3 deprecates (not ours to fix)
pytestmark = pytest.mark.filterwarnings("ignore::Warning:gradio.queueing")

FAST = dict(guidance=4.0, steps=4)  # a guidance other than the bundle's, few masked steps


@pytest.fixture(scope="module")
def pipe():
    from dcmotion.app.assets import default_model
    from dcmotion.pipelines import TextToMotion

    torch.set_num_threads(1)
    model = default_model()
    if model is None:
        pytest.skip("this installation has no bundled model (src/dcmotion/assets/model)")
    return TextToMotion.from_pretrained(model)


@pytest.fixture(scope="module")
def server(pipe, tmp_path_factory):
    """(URL, demo) of the demo served on a free localhost port, in a thread."""
    from dcmotion.app.serve import build_app, launch

    demo = build_app(pipe, model="bundled", workdir=tmp_path_factory.mktemp("serve-work"))
    url = launch(demo, "127.0.0.1", free_port(), block=False)
    yield url, demo
    demo.close(verbose=False)


def client(server, tmp_path) -> Client:
    """A new browser-like session (its own gr.State) downloading into tmp_path."""
    folder = tmp_path / f"client-{len(list(tmp_path.glob('client-*')))}"
    folder.mkdir()
    return Client(server[0], verbose=False, analytics_enabled=False, download_files=str(folder))


def generate(c: Client, prompt: str, seconds: float = 2.0, seed: int = 0):
    return c.predict(prompt, seconds, seed, FAST["guidance"], FAST["steps"], api_name="/generate")


def by_suffix(paths: list[str]) -> dict[str, str]:
    out = {}
    for p in paths:
        kind = "joints" if p.endswith("_joints.npy") else os.path.splitext(p)[1][1:]
        out[kind] = p
    return out


def test_a_generation_returns_the_files_dcmotion_generate_writes(server, pipe, tmp_path):
    c = client(server, tmp_path)
    animation, files, status, _source = generate(c, "a person walks forward", seed=3)
    got = by_suffix(files)
    stem = motion_stem(0, "a person walks forward")
    assert sorted(os.path.basename(p) for p in files) == sorted(motion_files(stem).values())
    assert animation.endswith(".gif") and open(animation, "rb").read(6) in (b"GIF89a", b"GIF87a")

    features, joints = np.load(got["npy"]), np.load(got["joints"])
    assert features.shape == (40, 263) and joints.shape == (40, 22, 3)  # 2 s at 20 fps
    bvh = read_bvh(got["bvh"])
    assert bvh.values.shape[0] == 40 and abs(bvh.frame_time - 1 / 20) < 1e-6
    np.testing.assert_allclose(bvh.positions[:, 0], joints[:, 0], atol=1e-4)  # pelvis, metres

    # the same motion the pipeline gives for these settings, as `dcmotion generate` would write
    direct = pipe("a person walks forward", 40, seed=3, **FAST)
    assert_written_features(features, direct.features[0])
    record = json.loads(open(got["json"], encoding="utf-8").read())
    assert record["text"] == "a person walks forward" and record["frames"] == 40
    assert record["settings"]["seed"] == 3 and record["settings"]["steps"] == 4
    assert record["files"] == motion_files(stem)
    assert "40 frames (2.0 s" in status


def test_durations_are_rounded_to_multiples_of_4_frames(server, tmp_path):
    _, files, status, _ = generate(client(server, tmp_path), "a person bows", seconds=2.3)
    assert np.load(by_suffix(files)["npy"]).shape[0] == 48  # 46 frames -> 48, as the CLI rounds
    assert "48 frames" in status


def test_two_sessions_at_once_each_get_their_own_motion(server, pipe, tmp_path):
    requests = [("a person runs forward", 1), ("a person raises both hands", 7)]
    clients = [client(server, tmp_path) for _ in requests]
    jobs = [
        c.submit(p, 2.0, s, FAST["guidance"], FAST["steps"], api_name="/generate")
        for c, (p, s) in zip(clients, requests)
    ]
    results = [job.result(timeout=120) for job in jobs]
    features = [np.load(by_suffix(r[1])["npy"]) for r in results]
    assert not np.array_equal(features[0], features[1])
    for (prompt, seed), feats, (_, _, status, _) in zip(requests, features, results):
        assert_written_features(feats, pipe(prompt, 40, seed=seed, **FAST).features[0])
        assert prompt in status

    # each session's "last motion" (gr.State) is its own: editing with no upload starts from it
    edits = [c.submit(None, 0.5, 1.5, "a person bows", 0, api_name="/edit") for c in clients]
    edited = [e.result(timeout=120) for e in edits]
    for (prompt, _), (_, _, status, source) in zip(requests, edited):
        assert f"the session's last motion (“{prompt}”): 0.5–1.5 s" in status
        assert "a person bows" in source


def test_bad_requests_show_a_message_and_the_server_carries_on(server, tmp_path):
    c = client(server, tmp_path)
    with pytest.raises(AppError, match="the prompt is empty"):
        generate(c, "   ")
    with pytest.raises(
        AppError,
        match=r"duration 100 s .* outside the model's range; expected "
        r"1\.0 to 9\.8 s \(20\.\.196 frames at 20 fps\)",
    ):
        generate(c, "a person walks forward", seconds=100)
    with pytest.raises(AppError, match="seed -1: expected a whole number"):
        generate(c, "a person walks forward", seed=-1)
    with pytest.raises(AppError, match="no motion to edit"):
        c.predict(None, 0.5, 1.0, "a person bows", 0, api_name="/edit")
    _, files, _, _ = generate(c, "a person walks forward")
    assert np.load(by_suffix(files)["npy"]).shape == (40, 263)


def test_edit_regenerates_a_range_of_an_uploaded_motion(server, tmp_path):
    # a rigid body (as real motions are), 3 s at 20 fps
    source = synthetic_t2m_joints(frames=60, turn=0.5, seed=2).astype(np.float32)
    path = tmp_path / "source_joints.npy"
    np.save(path, source)
    c = client(server, tmp_path)
    animation, files, status, info = c.predict(
        handle_file(str(path)), 1.0, 2.0, "a person raises both hands", 5, api_name="/edit"
    )
    joints = np.load(by_suffix(files)["joints"])
    assert joints.shape == (60, 22, 3)
    # frames outside the edited range are the source's own, up to the rigid skeleton fitted to
    # the whole edit (which every written motion is: planted feet pinned, by 3 cm at most);
    # inside, new motion
    assert np.linalg.norm(joints[:20] - source[:20], axis=-1).max() < 0.03
    assert np.linalg.norm(joints[40:] - source[40:], axis=-1).max() < 0.03
    assert np.abs(joints[20:40] - source[20:40]).max() > 0.05
    assert read_bvh(by_suffix(files)["bvh"]).values.shape[0] == 60
    record = json.loads(open(by_suffix(files)["json"], encoding="utf-8").read())
    assert record["edit"]["regenerate_s"] == [[1.0, 2.0]] and record["frames"] == 60
    assert "source_joints.npy: 1–2 s regenerated" in status
    assert animation.endswith(".gif") and "a person raises both hands" in info


def test_edit_refuses_files_that_are_not_motions_and_ranges_outside_the_source(server, tmp_path):
    c = client(server, tmp_path)
    not_motion = tmp_path / "table.npy"
    np.save(not_motion, np.zeros((5, 7), np.float32))
    with pytest.raises(
        AppError, match=r"shape \(5, 7\) is not a motion, .* expects \(T, 263\) features"
    ):
        c.predict(handle_file(str(not_motion)), 0.5, 1.0, "a person bows", 0, api_name="/edit")
    garbage = tmp_path / "broken.bvh"
    garbage.write_text("this is not a BVH file\n", encoding="utf-8")
    with pytest.raises(AppError, match="broken.bvh: not a readable BVH file"):
        c.predict(handle_file(str(garbage)), 0.5, 1.0, "a person bows", 0, api_name="/edit")

    source = tmp_path / "walk.npy"
    np.save(source, synthetic_motion("t2m", frames=40).astype(np.float32))  # 2 s
    with pytest.raises(AppError, match=r"range 1\.5-5 s is outside the source \(0-2\.00 s"):
        c.predict(handle_file(str(source)), 1.5, 5.0, "a person bows", 0, api_name="/edit")
    with pytest.raises(AppError, match=r"range 1\.5-1 s is empty"):
        c.predict(handle_file(str(source)), 1.5, 1.0, "a person bows", 0, api_name="/edit")
    with pytest.raises(AppError, match="the prompt is empty"):
        c.predict(handle_file(str(source)), 0.5, 1.0, "", 0, api_name="/edit")
    _, files, _, _ = c.predict(
        handle_file(str(source)), 0.5, 1.0, "a person bows", 0, api_name="/edit"
    )
    assert np.load(by_suffix(files)["joints"]).shape == (40, 22, 3)


def test_the_handlers_validate_before_any_work(pipe, tmp_path):
    from dcmotion.app.serve import DemoHandlers

    h = DemoHandlers(pipe, workdir=tmp_path)
    assert h.seconds_range == (1.0, 9.8)
    assert h.frames_for(2.0) == 40 and h.frames_for(1.0) == 20 and h.frames_for(9.8) == 196
    for bad, message in [
        (None, "duration is empty"),
        (0.5, r"duration 0\.5 s \(8 frames\)"),
        (float("nan"), "duration nan s is not a number"),
    ]:
        with pytest.raises(ValueError, match=message):
            h.frames_for(bad)
    with pytest.raises(ValueError, match=r"steps 2\.5: expected a whole number >= 1"):
        h.generate("a person walks", 2.0, 0, 4.0, 2.5)
    assert list(tmp_path.iterdir()) == []  # nothing written for a refused request


def test_cli_serve_refuses_a_taken_port_before_loading_the_model(capsys):
    import socket

    from dcmotion.app.cli import main

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        port = sock.getsockname()[1]
        assert main(["serve", "--port", str(port)]) == 1  # runtime: the port is taken
    assert f"cannot listen on 127.0.0.1:{port}" in capsys.readouterr().err
    assert main(["serve", "--port", "70000"]) == 2
    assert "--port 70000: expected 1 to 65535" in capsys.readouterr().err


def test_one_request_at_a_time_reaches_the_model(server):
    """The queue runs generate and edit one at a time (one model; the CPU has no room for two)."""
    demo = server[1]
    fns = [f for f in demo.fns.values() if f.name in ("generate", "edit")]
    assert fns and all(f.concurrency_id == "model" and f.concurrency_limit == 1 for f in fns)


def test_the_viewer_page_its_scripts_and_the_glb_are_served_by_the_demo(server, tmp_path):
    """The 3D viewer's files come from the package through the demo's own address, as the
    iframe asks for them: page, module scripts with a JavaScript type, and the motion's GLB."""
    import re
    import urllib.request
    from urllib.parse import unquote

    from dcmotion.app.viewer import viewer_dir, viewer_html

    url = server[0].rstrip("/") + "/"
    _, files, _, _ = generate(client(server, tmp_path), "a person walks forward")
    glb = next(p for p in files if p.endswith(".glb"))
    # the demo's own request folder, as the viewer is told it (the client downloaded a copy)
    served_glb = next(
        server[1].dcmotion_handlers.workdir.glob(f"request-*/{os.path.basename(glb)}")
    )
    src = re.search(r'src="([^"]+)"', viewer_html(served_glb)).group(1).replace("&amp;", "&")
    page, query = src.split("?glb=")
    assert page == "gradio_api/file=" + str(viewer_dir() / "viewer.html")
    for name, kind in (
        ("viewer.html", "text/html"),
        ("viewer.js", "javascript"),
        ("three.min.js", "javascript"),
    ):
        with urllib.request.urlopen(url + "gradio_api/file=" + str(viewer_dir() / name)) as r:
            assert r.status == 200 and kind in r.headers["Content-Type"], name
    with urllib.request.urlopen(url + "gradio_api/file=" + unquote(query)) as r:
        assert r.read(4) == b"glTF"  # the binary glTF magic
    assert "viewer.html" in viewer_html(None) and "?glb=" not in viewer_html(None)


def test_the_guidance_slider_starts_at_the_models_default(server, pipe):
    """The page offers the model's own token guidance (the bundle sets it), not a fixed 4."""
    import gradio as gr

    (slider,) = [
        b
        for b in server[1].blocks.values()
        if isinstance(b, gr.Slider) and b.label == "Guidance (structural tokens)"
    ]
    assert slider.value == pipe.generator.config.sampling_guidance
