"""`dcmotion serve`: the web demo, a Gradio page around one `TextToMotion` pipeline.

Two tabs:

- Generate: a prompt, a duration (seconds, rounded to multiples of 4 frames as `dcmotion
  generate` does), a seed, the token generator's guidance and steps. The page plays the motion
  in a 3D viewer (`dcmotion.app.viewer`: three.js from the package, playing the GLB; orbit,
  play/pause, a time slider) and offers the files `dcmotion generate` writes for one sample
  (BVH, GLB, features and joints `.npy`, the GIF, the JSON record), written by the same
  `write_motion`.
- Edit: regenerate a time range of a motion (an uploaded `.npy` / `.bvh`, or the last motion
  made in this browser session) with a new prompt (`dcmotion.pipelines.editing.edit`).

Everything runs offline: no share link, no telemetry (GRADIO_ANALYTICS_ENABLED=False, set
before Gradio is imported), no run history (it offers Hugging Face storage), and the default
theme's fonts are Gradio's own files (`LocalFont`) and the viewer's scripts are the package's,
so the page loads no font, script or style from another host (tests/test_browser.py checks
every request the page makes).

Requests go through Gradio's queue one at a time (`concurrency_id="model"`: one model, and on
a CPU two generations at once would only halve each one's speed); each browser session keeps
its own last motion (`gr.State`), and each request writes into its own temporary folder, so two
people at once never see each other's files. A bad input (empty prompt, duration outside the
model's range, an upload that is not a motion, an edit range outside the source) is shown in
the page as an error naming the value; the server keeps running. At most `max_queue` requests
wait (more are refused as "queue full"), and an upload beyond `dcmotion.io.limits` (5 minutes
of motion, 64 MiB) is refused from its size and header in the check that runs before the
model's queue, so one person's oversized file never holds the model while others wait.
Requests are not batched together: Gradio's batch mode shares one session state among the
batched requests, and each session keeps its own last motion.
"""

from __future__ import annotations

import os

# Gradio's telemetry and version check (Blocks, gradio_client) read this; set before Gradio is
# imported, and unconditionally: the demo never phones home.
os.environ["GRADIO_ANALYTICS_ENABLED"] = "False"

import atexit  # noqa: E402
import html  # noqa: E402
import logging  # noqa: E402
import math  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from functools import wraps  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from dcmotion.app.records import edit_record, generation_record  # noqa: E402
from dcmotion.app.viewer import viewer_dir, viewer_html  # noqa: E402
from dcmotion.extras import require  # noqa: E402
from dcmotion.pipelines.text_to_motion import GUIDANCE_MAX  # noqa: E402

gr = require("gradio", "demo", "the web demo (dcmotion serve)")

__all__ = ["build_app", "serve", "launch", "wait", "DemoHandlers", "SessionMotion"]

log = logging.getLogger(__name__)

#: Request folders older than this are removed when a new request comes (Gradio has copied
#: their files into its own cache by then, which `delete_cache` empties on the same schedule).
KEEP_FILES_S = 3600
#: The order of the download list: what most people want first.
DOWNLOAD_ORDER = ("bvh", "glb", "features", "joints", "animation", "record")

EXAMPLE_PROMPTS = [
    "a person walks forward and turns left.",
    "a person raises both hands.",
    "a person runs forward energetically.",
    "a person bows politely.",
]


@dataclass
class SessionMotion:
    """The last motion of one browser session (kept in `gr.State`, never shared).

    joints: (T, 22, 3) float32 positions in metres, Y up. fps: frames per second.
    text: the prompt it was made from. glb: the GLB written for it (the 3D viewer plays it).
    """

    joints: np.ndarray
    fps: float
    text: str
    glb: str | None = None

    def describe(self) -> str:
        frames = self.joints.shape[0]
        return (
            f"the last motion made in this browser tab: \u201c{_escape(self.text)}\u201d, "
            f"{frames} frames ({frames / self.fps:.1f} s at {self.fps:g} fps)"
        )


def _escape(text: str) -> str:
    """Text for a message or Markdown that Gradio renders as HTML: <, > and & escaped."""
    return html.escape(str(text), quote=False)


def _user_errors(fn):
    """Show ValueError (and subclasses: PipelineError, EditError, MotionFileError, ...) in the
    page as a `gr.Error` with its message; anything else as an internal error, logged with its
    traceback. Either way the request ends and the server carries on."""

    @wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except gr.Error:
            raise
        except ValueError as exc:
            raise gr.Error(_escape(" ".join(str(exc).split())), print_exception=False) from None
        except Exception as exc:  # noqa: BLE001 - one failed request must not stop the server
            log.exception("dcmotion serve: request failed")
            raise gr.Error(
                f"internal error ({_escape(type(exc).__name__)}: "
                f"{_escape(str(exc))}); the server log has the details"
            ) from None

    return wrapper


class DemoHandlers:
    """The page's event handlers, callable without a server (the tests call them directly).

    Args:
        pipe: a loaded `TextToMotion`.
        model: what the records name as the model (a path or a label).
        workdir: where the per-request folders go (default: a new temporary folder).
    """

    def __init__(
        self, pipe, model: str | os.PathLike = "", workdir: str | os.PathLike | None = None
    ) -> None:
        self.pipe = pipe
        self.model = str(model)
        self.fps = pipe.fps
        self.length_range = pipe.length_range  # (min, max) frames
        self.hashes = pipe.hashes()
        if workdir is None:
            workdir = tempfile.mkdtemp(prefix="dcmotion-serve-")
            atexit.register(shutil.rmtree, workdir, ignore_errors=True)
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)

    # -- the range the page offers ------------------------------------------------------------
    @property
    def seconds_range(self) -> tuple[float, float]:
        """(min, max) duration in seconds (the pipeline's `length_range` at its fps)."""
        lo, hi = self.length_range
        return lo / self.fps, hi / self.fps

    def frames_for(self, seconds) -> int:
        """Frames for a duration in seconds: rounded to a multiple of 4 frames, inside the
        model's range; ValueError naming the value and the range otherwise."""
        lo, hi = self.length_range
        lo_s, hi_s = self.seconds_range
        expected = f"expected {lo_s:.1f} to {hi_s:.1f} s ({lo}..{hi} frames at {self.fps:g} fps)"
        if seconds is None:
            raise ValueError(f"duration is empty; {expected}")
        seconds = float(seconds)
        if not math.isfinite(seconds):
            raise ValueError(f"duration {seconds} s is not a number; {expected}")
        frames = self.pipe.round_frames(seconds * self.fps)
        if not lo <= frames <= hi:
            raise ValueError(
                f"duration {seconds:g} s ({frames} frames) is outside the model's range; {expected}"
            )
        return frames

    @property
    def default_guidance(self) -> float:
        """The model's token guidance (`GeneratorConfig.sampling_guidance`), the slider's start."""
        from dcmotion.generators.transformer import GeneratorConfig

        guidance = self.pipe.default_guidance
        return float(GeneratorConfig.sampling_guidance) if guidance is None else guidance

    # -- handlers -------------------------------------------------------------------------------
    def check_generate(
        self, prompt: str, seconds: float, seed: float, guidance: float, steps: float
    ) -> tuple[str, int, int, float, int]:
        """The Generate tab's inputs as (text, frames, seed, guidance, steps); ValueError
        naming the first bad one. The page runs this first, without waiting for the model, so a
        bad input is answered at once and the last result stays on the page."""
        return (
            _check_prompt(prompt),
            self.frames_for(seconds),
            _check_seed(seed),
            _check_number("guidance", guidance, minimum=0.0, maximum=GUIDANCE_MAX),
            _check_int("steps", steps, minimum=1),
        )

    def generate(self, prompt: str, seconds: float, seed: float, guidance: float, steps: float):
        """Generate tab: -> (GIF path, [download paths], status markdown, SessionMotion,
        edit-tab source markdown)."""
        text, frames, seed, guidance, steps = self.check_generate(
            prompt, seconds, seed, guidance, steps
        )
        t0 = time.perf_counter()
        result = self.pipe(text, frames, seed=seed, guidance=guidance, steps=steps)
        gen_s = time.perf_counter() - t0
        record = generation_record(text, result, self.model, self.hashes, gen_s)
        animation, downloads, glb = self._write(
            text, result.features[0], result.joints[0], result.fps, record
        )
        motion = SessionMotion(np.asarray(result.joints[0], np.float32), result.fps, text, glb)
        status = (
            f"\u201c{_escape(text)}\u201d: {frames} frames ({frames / result.fps:.1f} s "
            f"at {result.fps:g} fps), seed {seed}, guidance {guidance:g}, {steps} steps; "
            f"generated in {gen_s:.1f} s"
        )
        return animation, downloads, status, motion, f"Editing {motion.describe()}."

    def check_edit(
        self,
        upload,
        last: SessionMotion | None,
        start_s: float,
        end_s: float,
        prompt: str,
        seed: float,
    ):
        """The Edit tab's inputs as (text, seed, start s, end s, source joints (T, 22, 3)
        metres, source name); ValueError naming the first bad one (the range itself is checked
        against the source by `editing.edit`)."""
        from dcmotion.pipelines import editing  # imported here: the Generate tab works without it

        text = _check_prompt(prompt)
        seed = _check_seed(seed)
        start = _check_number("start", start_s)
        end = _check_number("end", end_s)
        if upload:
            path = Path(upload)  # gr.File(type="filepath"): the uploaded copy's path
            source_joints = editing.load_source(path)
            source_name = path.name
        elif last is not None:
            source_joints = last.joints
            source_name = f"the session's last motion (\u201c{last.text}\u201d)"
        else:
            raise ValueError(
                "no motion to edit: upload a .npy (features (T, 263) or joints "
                "(T, 22, 3)) or a .bvh, or generate one in the Generate tab first"
            )
        return text, seed, start, end, source_joints, source_name

    def edit(
        self,
        upload,
        last: SessionMotion | None,
        start_s: float,
        end_s: float,
        prompt: str,
        seed: float,
    ):
        """Edit tab: regenerate [start_s, end_s) of the uploaded motion, or of the session's
        last one when nothing is uploaded -> the same outputs as `generate`."""
        from dcmotion.pipelines import editing

        text, seed, start, end, source_joints, source_name = self.check_edit(
            upload, last, start_s, end_s, prompt, seed
        )
        t0 = time.perf_counter()
        result = editing.edit(self.pipe, source_joints, text, regenerate=[(start, end)], seed=seed)
        gen_s = time.perf_counter() - t0
        joints = np.asarray(result.joints, np.float32)
        frames = joints.shape[0]
        record = edit_record(
            text,
            result,
            "t2m",
            self.model,
            self.hashes,
            edit={
                "source": source_name,
                "source_frames": int(np.shape(source_joints)[0]),
                "regenerate_s": [[start, end]],
            },
            timings_s={"total": round(gen_s, 4)},
        )
        animation, downloads, glb = self._write(text, result.features, joints, result.fps, record)
        motion = SessionMotion(joints, float(result.fps), text, glb)
        status = (
            f"{_escape(source_name)}: {start:g}\u2013{end:g} s regenerated as "
            f"\u201c{_escape(text)}\u201d ({frames} frames, seed {seed}); "
            f"edited in {gen_s:.1f} s"
        )
        return animation, downloads, status, motion, f"Editing {motion.describe()}."

    # -- files ----------------------------------------------------------------------------------
    def _write(self, text: str, features, joints, fps: float, record: dict[str, Any]):
        """One request's files in a folder of its own -> (GIF path, download paths, GLB path or
        None)."""
        from dcmotion.io.outputs import StagedOutputs, motion_stem, write_motion

        self._prune()
        folder = Path(tempfile.mkdtemp(prefix="request-", dir=self.workdir))
        stem = motion_stem(0, text)
        try:
            with StagedOutputs(folder) as outputs:
                files = write_motion(outputs, stem, features, joints, "t2m", fps, text, record)
        except BaseException:
            shutil.rmtree(folder, ignore_errors=True)
            raise
        downloads = [str(folder / files[k]) for k in DOWNLOAD_ORDER if k in files]
        glb = str(folder / files["glb"]) if "glb" in files else None
        return str(folder / files["animation"]), downloads, glb

    def _prune(self) -> None:
        cutoff = time.time() - KEEP_FILES_S
        for old in self.workdir.glob("request-*"):
            try:
                if old.stat().st_mtime < cutoff:
                    shutil.rmtree(old, ignore_errors=True)
            except OSError:
                pass  # removed by a concurrent prune


def _check_prompt(prompt) -> str:
    text = "" if prompt is None else str(prompt).strip()
    if not text:
        raise ValueError(
            "the prompt is empty; describe a motion, e.g. \u201ca person walks "
            "forward and turns left.\u201d"
        )
    return text


def _check_number(
    name: str, value, minimum: float | None = None, maximum: float | None = None
) -> float:
    if value is None:
        raise ValueError(f"{name} is empty; expected a number")
    value = float(value)
    if (
        not math.isfinite(value)
        or (minimum is not None and value < minimum)
        or (maximum is not None and value > maximum)
    ):
        bound = f" >= {minimum:g}" if minimum is not None else ""
        bound += f"{' and' if bound else ''} <= {maximum:g}" if maximum is not None else ""
        raise ValueError(f"{name} {value}: expected a finite number{bound}")
    return value


def _check_int(name: str, value, minimum: int) -> int:
    number = _check_number(name, value)
    if number != int(number) or number < minimum:
        raise ValueError(f"{name} {number:g}: expected a whole number >= {minimum}")
    return int(number)


def _check_seed(seed) -> int:
    number = _check_number("seed", seed)
    if number != int(number) or not 0 <= number < 2**63:
        raise ValueError(f"seed {number:g}: expected a whole number from 0 to 2**63 - 1")
    return int(number)


# -- the page ---------------------------------------------------------------------------------
def build_app(
    pipe,
    model: str | os.PathLike = "",
    workdir: str | os.PathLike | None = None,
    max_queue: int = 32,
) -> gr.Blocks:
    """The demo page around a loaded `TextToMotion` (`launch` serves it).

    API names (for `gradio_client`): "/generate" (prompt, seconds, seed, guidance, steps) and
    "/edit" (upload or None, start_s, end_s, prompt, seed); each returns (GIF, [BVH, GLB,
    features .npy, joints .npy, GIF, JSON record], status, what the Edit tab will edit next).
    A client's session keeps its last motion, as a browser's does. `max_queue`: requests
    waiting at most, beyond which a new one is refused ("queue full").
    """
    handlers = DemoHandlers(pipe, model=model, workdir=workdir)
    # served as they are through Gradio's file route: the viewer's page and scripts (package
    # data), and the request folders, whose GLBs the viewer fetches (and whose files the
    # downloads link to, without copies in Gradio's cache)
    gr.set_static_paths([p for p in (viewer_dir(), handlers.workdir) if p is not None])
    lo_s, hi_s = handlers.seconds_range
    step_s = handlers.pipe.frame_unit / handlers.fps

    with gr.Blocks(
        title="dcmotion: text to motion",
        analytics_enabled=False,
        delete_cache=(KEEP_FILES_S, KEEP_FILES_S),
    ) as demo:
        demo.dcmotion_handlers = handlers  # for tests and embedding
        last = gr.State(None)
        gr.Markdown(
            "# dcmotion: text to motion\n"
            "Describe a motion in a sentence; the model draws a 22-joint skeleton doing it "
            "(DC-Motion: structural tokens, then a residual diffusion). The bundled model knows "
            "walking, running, raising and waving hands, bowing and a few single actions, in "
            "styles such as *happy*, *tired* or *elderly*. Left limbs are blue; right limbs "
            "are red in the 3D view (drag to orbit) and orange in the GIF."
        )
        with gr.Tab("Generate"):
            with gr.Row():
                with gr.Column():
                    prompt = gr.Textbox(
                        label="Prompt",
                        lines=1,
                        max_lines=3,
                        elem_id="prompt",
                        placeholder=EXAMPLE_PROMPTS[0],
                    )
                    seconds = gr.Number(
                        label="Duration (seconds)",
                        value=min(max(4.0, lo_s), hi_s),
                        step=step_s,
                        info=f"{lo_s:.1f} to {hi_s:.1f} s, rounded to multiples of "
                        f"{handlers.pipe.frame_unit} frames ({step_s:g} s)",
                        elem_id="seconds",
                    )
                    seed = gr.Number(
                        label="Seed",
                        value=0,
                        precision=0,
                        info="the same seed gives the same motion",
                    )
                    with gr.Accordion("Sampling", open=True):
                        guidance = gr.Slider(
                            0.0,
                            10.0,
                            value=handlers.default_guidance,
                            step=0.5,
                            label="Guidance (structural tokens)",
                        )
                        steps = gr.Slider(1, 20, value=10, step=1, label="Masked generation steps")
                    button = gr.Button("Generate", variant="primary", elem_id="generate")
                    gr.Examples(EXAMPLE_PROMPTS, inputs=[prompt], label="Examples")
                with gr.Column():
                    viewer = gr.HTML(viewer_html(None), elem_id="viewer")
                    status = gr.Markdown(elem_id="status")
                    downloads = gr.File(
                        label="Downloads: BVH, GLB, features .npy, joints .npy, GIF, JSON record",
                        file_count="multiple",
                        interactive=False,
                        elem_id="downloads",
                    )
                    with gr.Accordion("Animation (GIF)", open=False):
                        animation = gr.Image(
                            label="Animation",
                            type="filepath",
                            format="gif",
                            interactive=False,
                            elem_id="animation",
                            buttons=["download", "fullscreen"],
                        )
        with gr.Tab("Edit"):
            with gr.Row():
                with gr.Column():
                    source_info = gr.Markdown(
                        "Upload a motion, or generate one in the Generate tab: the last motion "
                        "made in this browser tab is edited when nothing is uploaded."
                    )
                    upload = gr.File(
                        label="Motion to edit: .npy (features (T, 263) or joints "
                        "(T, 22, 3)) or .bvh",
                        file_types=[".npy", ".bvh"],
                        type="filepath",
                        elem_id="upload",
                    )
                    with gr.Row():
                        start_s = gr.Number(label="From (seconds)", value=1.0, step=step_s)
                        end_s = gr.Number(label="To (seconds)", value=2.0, step=step_s)
                    edit_prompt = gr.Textbox(
                        label="Prompt for the range",
                        lines=1,
                        max_lines=3,
                        placeholder="a person raises both hands.",
                        elem_id="edit-prompt",
                    )
                    edit_seed = gr.Number(label="Seed", value=0, precision=0)
                    edit_button = gr.Button(
                        "Regenerate the range", variant="primary", elem_id="edit"
                    )
                with gr.Column():
                    edit_viewer = gr.HTML(viewer_html(None), elem_id="edit-viewer")
                    edit_status = gr.Markdown()
                    edit_downloads = gr.File(
                        label="Downloads", file_count="multiple", interactive=False
                    )
                    with gr.Accordion("Edited motion (GIF)", open=False):
                        edit_animation = gr.Image(
                            label="Edited motion",
                            type="filepath",
                            format="gif",
                            interactive=False,
                            buttons=["download", "fullscreen"],
                        )

        # Each button first checks its inputs (no outputs, and no waiting for the model: a bad
        # input is answered at once and the last result stays on the page), then runs the model
        # step, which checks again (API clients call it directly). The check is queued too:
        # Gradio's page shows the errors of queued events only.
        def check_generate(*inputs) -> None:
            handlers.check_generate(*inputs)

        def check_edit(*inputs) -> None:
            handlers.check_edit(*inputs)

        # the viewer follows the session's last motion (the API's outputs stay as they were)
        def show(motion: SessionMotion | None) -> str:
            return viewer_html(None if motion is None else motion.glb)

        quick = dict(outputs=None, concurrency_limit=None, api_visibility="private")
        model_step = dict(concurrency_id="model", concurrency_limit=1)
        gen_inputs = [prompt, seconds, seed, guidance, steps]
        outputs = [animation, downloads, status, last, source_info]
        generate = _user_errors(handlers.generate)
        viewer_step = dict(concurrency_limit=None, api_visibility="private")
        button.click(_user_errors(check_generate), gen_inputs, **quick).success(
            generate, gen_inputs, outputs, api_name="generate", **model_step
        ).success(show, [last], [viewer], **viewer_step)
        prompt.submit(_user_errors(check_generate), gen_inputs, **quick).success(  # Enter
            generate, gen_inputs, outputs, api_visibility="private", **model_step
        ).success(show, [last], [viewer], **viewer_step)
        edit_inputs = [upload, last, start_s, end_s, edit_prompt, edit_seed]
        edit_outputs = [edit_animation, edit_downloads, edit_status, last, source_info]
        edit_button.click(_user_errors(check_edit), edit_inputs, **quick).success(
            _user_errors(handlers.edit), edit_inputs, edit_outputs, api_name="edit", **model_step
        ).success(show, [last], [edit_viewer], **viewer_step)
    demo.queue(max_size=max_queue, default_concurrency_limit=1)
    return demo


def launch(
    demo: gr.Blocks,
    host: str = "127.0.0.1",
    port: int | None = 7860,
    *,
    block: bool = True,
    quiet: bool = True,
) -> str:
    """Serve `demo` offline at host:port (None: a free port from 7860 on) -> its local URL.

    block: wait until Ctrl-C (then close the server and re-raise KeyboardInterrupt); False
    returns at once with the server running in a thread (`demo.close()` stops it).
    """
    if port is not None and not 1 <= int(port) <= 65535:
        raise ValueError(f"port {port}: expected 1 to 65535")
    _, url, _ = demo.launch(
        server_name=host,
        server_port=port,
        share=False,
        prevent_thread_lock=True,
        quiet=quiet,
        inbrowser=False,
        show_error=True,
        run_history=False,
        enable_monitoring=False,
        mcp_server=False,
        ssr_mode=False,
        pwa=False,
        footer_links=["api", "settings"],
        max_file_size="50mb",
    )
    if block:
        wait(demo)
    return url


def wait(demo: gr.Blocks) -> None:
    """Block until the server stops; Ctrl-C closes it and re-raises KeyboardInterrupt."""
    try:
        while demo.is_running:
            time.sleep(0.2)
    except KeyboardInterrupt:
        demo.close(verbose=False)
        raise


def serve(
    host: str = "127.0.0.1",
    port: int = 7860,
    model: str | os.PathLike | None = None,
    threads: int | None = None,
) -> None:
    """Load the pipeline once (`model`, default the bundled one), print the URL and serve the
    demo until Ctrl-C. `threads`: torch CPU threads (None: torch's choice)."""
    from dcmotion.app.assets import load_model, model_or_default
    from dcmotion.app.runtime import check_port, set_threads

    set_threads(threads)
    path = model_or_default(model)
    check_port(host, port)  # before the model loads: a taken port fails at once
    start = time.perf_counter()
    pipe = load_model(model)
    model = path
    demo = build_app(pipe, model=model)
    url = launch(demo, host, port, block=False)
    print(
        f"dcmotion serve: {url} (model {model}, loaded in {time.perf_counter() - start:.1f} s); "
        "Ctrl-C stops the server",
        flush=True,
    )
    wait(demo)
