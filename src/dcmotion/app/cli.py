"""The `dcmotion` command: argument parsing only; each subcommand calls into the package.

Adding a subcommand is one decorated function:

    @command("evaluate", "score generated motions", [
        arg("folder", type=Path, help="..."),
        arg("--replications", type=int, default=20),
    ])
    def evaluate(args: argparse.Namespace) -> int:
        from dcmotion.evaluation import run  # imported here: `dcmotion --help` stays fast
        ...
        return 0

Errors are printed as one line, `dcmotion: error: ...`; `--debug` shows the traceback instead.
Exit status 2 is a usage error (a bad option value or combination, an output that exists:
argparse's own errors, `CommandError`, `UsageError` and `OutputExistsError`); 1 is a runtime
error the package raises on purpose (ValueError and its subclasses such as MotionShapeError and
MotionFileError: a file that cannot be used, a damaged model; OSError from the file system), and
also a command that needs an optional dependency which is not installed (the message names the
extra to install, `pip install 'dcmotion[demo]'`). Ctrl-C exits with 130. Outputs are written
atomically by the package, so none of these leaves a partial file.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from dcmotion import __version__
from dcmotion.app.assets import load_model, model_or_default
from dcmotion.app.runtime import UsageError, resolve_precision, set_threads
from dcmotion.app.stages import TRAIN_STAGES
from dcmotion.extras import MissingExtraError
from dcmotion.io.files import OutputExistsError
from dcmotion.recipes.paper import TABLES  # data only: `dcmotion --help` lists the tables

__all__ = ["main", "build_parser", "command", "arg", "CommandError"]

EXIT_ERROR = 1  # a runtime error: bad input data, a damaged model, the file system
EXIT_USAGE = 2  # how the command was called (argparse uses 2 as well)
#: a command needs an optional dependency that is not installed (the message names the extra)
EXIT_MISSING_EXTRA = 1
EXIT_INTERRUPTED = 130


class CommandError(Exception):
    """A problem with how a command was called (e.g. an output exists); printed as one line."""


# --- registry: one decorated function per subcommand ---------------------------------------------
_Handler = Callable[[argparse.Namespace], int | None]
_COMMANDS: list[tuple[str, str, list[tuple[tuple, dict]], _Handler]] = []


def arg(*flags: str, **kwargs) -> tuple[tuple, dict]:
    """One `add_argument` call, recorded for `command`."""
    return flags, kwargs


def command(name: str, help: str, arguments: Sequence[tuple[tuple, dict]] = ()):
    """Register `fn(args) -> exit code` as the subcommand `name` with these arguments."""

    def register(fn: _Handler) -> _Handler:
        _COMMANDS.append((name, help, list(arguments), fn))
        return fn

    return register


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dcmotion", description="DC-Motion: text-to-motion and the HumanML3D representation."
    )
    parser.add_argument("--version", action="version", version=f"dcmotion {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, help_text, arguments, fn in _COMMANDS:
        sub = subparsers.add_parser(name, help=help_text, description=fn.__doc__)
        for flags, kwargs in arguments:
            sub.add_argument(*flags, **kwargs)
        # also accepted after the subcommand; SUPPRESS keeps the top-level value otherwise
        sub.add_argument(
            "--debug",
            action="store_true",
            default=argparse.SUPPRESS,
            help="show tracebacks on errors",
        )
        sub.set_defaults(handler=fn)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `dcmotion` console script; returns the exit status."""
    parser = build_parser()
    # `key=value` config overrides may come anywhere after the subcommand (train)
    args, extra = parser.parse_known_args(argv)
    overrides = [e for e in extra if "=" in e and not e.startswith("-")]
    rest = [e for e in extra if e not in overrides]
    if rest or (overrides and not hasattr(args, "overrides")):
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    if hasattr(args, "overrides"):
        args.overrides = list(args.overrides or []) + overrides
    args.argv = list(sys.argv[1:] if argv is None else argv)  # what records name as the command
    try:
        return int(args.handler(args) or 0)
    except KeyboardInterrupt:
        print("dcmotion: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except MissingExtraError as exc:
        if args.debug:
            raise
        print(f"dcmotion: error: {exc}", file=sys.stderr)
        return EXIT_MISSING_EXTRA
    except (ValueError, OSError, CommandError) as exc:
        if args.debug:
            raise
        print(f"dcmotion: error: {_one_line(exc)}", file=sys.stderr)
        usage = isinstance(exc, CommandError | UsageError | OutputExistsError)
        return EXIT_USAGE if usage else EXIT_ERROR


def _one_line(exc: BaseException) -> str:
    """The error as one line: `FILE: reason` for OSError, newlines folded otherwise."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        return f"{exc.filename}: {exc.strerror}"
    return " ".join(str(exc).split()) or type(exc).__name__


def _check_output(path: Path, force: bool, suffixes: Sequence[str]) -> None:
    """Refuse an existing output unless --force, and a suffix no writer knows, before any work."""
    if path.suffix.lower() not in suffixes:
        raise CommandError(
            f"{path}: unknown output format {path.suffix or '(no suffix)'!r}; expected one of "
            f"{', '.join(suffixes)}"
        )
    if path.is_dir():
        raise CommandError(f"{path}: is a directory; expected a file name")
    if path.exists() and not force:
        raise CommandError(f"{path}: already exists; pass --force to overwrite it")
    # an output folder that is a file is found by atomic_path, before anything is drawn


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (value > 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _number_in(lo: float, hi: float) -> Callable[[str], float]:
    """An argparse type: a finite number in [lo, hi] (NaN, inf and 1e30 are usage errors)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = float("nan")
        if not (math.isfinite(value) and lo <= value <= hi):
            raise argparse.ArgumentTypeError(
                f"expected a finite number in [{lo:g}, {hi:g}], got {text!r}"
            )
        return value

    return parse


def _int_in(lo: int, hi: int) -> Callable[[str], int]:
    """An argparse type: an integer in [lo, hi], the bounds named in the error."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected an integer in [{lo}, {hi}], got {text!r}"
            ) from None
        if not lo <= value <= hi:
            shown = "2**64 - 1" if hi == SEED_MAX else str(hi)
            raise argparse.ArgumentTypeError(f"expected an integer in [{lo}, {shown}], got {text}")
        return value

    return parse


#: Sampling options' bounds (TextToMotion checks the same ones for library callers).
SEED_MAX = 2**64 - 1
_seed = _int_in(0, SEED_MAX)
_guidance = _number_in(0.0, 100.0)
_temperature = _number_in(0.0, 100.0)
_steps = _int_in(1, 1000)
_contact_steps = _int_in(0, 1000)  # dcmotion.diffusion.guidance.MAX_STEPS
#: Samples `generate` runs through the networks together: memory grows with it, about 2 MiB
#: per 196-frame sample (a batch of 16 adds ~30 MiB to the loaded bundled model).
GENERATE_BATCH = 16
#: The most samples one `generate` makes: every file is staged until all are done, so
#: (prompts x --num-samples) is bounded; split larger jobs over several runs.
MAX_SAMPLES = 1000


# --- render --------------------------------------------------------------------------------------
@command(
    "render",
    "draw a motion .npy (features or joints) as a GIF or MP4",
    [
        arg(
            "file",
            type=Path,
            metavar="FILE.npy",
            help="features (T, 263 | 251) or joints (T, 22 | 21, 3)",
        ),
        arg(
            "-o",
            "--output",
            type=Path,
            required=True,
            metavar="OUT",
            help="clip.gif or clip.mp4 (the suffix picks the format)",
        ),
        # checked by dcmotion.motion.get_skeleton, so the list of skeletons lives in one place
        arg("--skeleton", help="t2m or kit (default: inferred from the shape)"),
        arg("--mean", type=Path, metavar="Mean.npy", help="de-normalise features with this mean"),
        arg("--std", type=Path, metavar="Std.npy", help="... and this std (both or neither)"),
        arg("--caption", help="title drawn above the figure"),
        arg("--fps", type=_positive_float, help="playback rate (default: the skeleton's)"),
        arg("--force", action="store_true", help="overwrite OUT if it exists"),
    ],
)
def render(args: argparse.Namespace) -> int:
    """Draw a motion as a stick figure: left limbs blue, right limbs orange, ground at y = 0."""
    from dcmotion.io.render import VIDEO_SUFFIXES, load_joints, render_motion

    _check_output(args.output, args.force, VIDEO_SUFFIXES)
    if (args.mean is None) != (args.std is None):
        raise CommandError("--mean and --std go together; pass both or neither")
    start = time.perf_counter()
    joints, skel = load_joints(args.file, args.skeleton, mean=args.mean, std=args.std)
    fps = args.fps or skel.fps
    render_motion(args.output, joints, skel, caption=args.caption, fps=fps)
    print(
        f"{args.output}: {len(joints)} frames, {fps:g} fps, skeleton {skel.name} "
        f"({time.perf_counter() - start:.1f} s)"
    )
    return 0


# --- demo ----------------------------------------------------------------------------------------
#: --threads of demo, generate and edit
THREADS_ARG = arg(
    "--threads",
    type=int,
    metavar="N",
    help="CPU threads for torch (default: the cores other programs leave free, "
    "measured at start; docs/performance.md)",
)
#: What `dcmotion demo` generates without --source.
DEMO_TEXT = "a person walks forward and turns left."
DEMO_SECONDS = 6.0


def _first_caption(source: Path) -> str | None:
    """The first caption of HumanML3D's `texts/<id>.txt` beside `new_joint_vecs/<id>.npy`."""
    from dcmotion.data import read_captions

    texts = source.parent.parent / "texts" / f"{source.stem}.txt"
    if not texts.is_file():
        return None
    return read_captions(texts)[0].caption


@command(
    "demo",
    "generate one motion with the bundled model (or render --source) as GIF, joints and a "
    "contact sheet",
    [
        arg("-o", "--output", type=Path, required=True, metavar="DIR", help="output folder"),
        arg(
            "--text",
            default=DEMO_TEXT,
            help=f"the sentence to generate (default {DEMO_TEXT!r}, {DEMO_SECONDS:g} s, seed 0)",
        ),
        arg(
            "--source",
            type=Path,
            metavar="FILE.npy",
            help="render this motion (features or joints) instead of generating one",
        ),
        arg(
            "--caption",
            help="title (default: the sentence, or for --source the first caption in "
            "texts/<id>.txt beside new_joint_vecs/<id>.npy)",
        ),
        THREADS_ARG,
        arg("--force", action="store_true", help="overwrite existing outputs"),
    ],
)
def demo(args: argparse.Namespace) -> int:
    """Write DIR/<stem>.gif, DIR/<stem>_joints.npy and DIR/<stem>_sheet.png, all or nothing."""
    if args.source is not None and not args.source.is_file():
        raise CommandError(
            f"{args.source}: no such file; pass --source FILE.npy (features or joints) or "
            "leave it out to generate a motion"
        )
    if not args.text.strip():
        raise CommandError("--text is empty; give a sentence")
    if args.output.exists() and not args.output.is_dir():
        raise CommandError(f"{args.output}: is a file, expected an output folder")

    from dcmotion.io.files import save_npy
    from dcmotion.io.outputs import StagedOutputs
    from dcmotion.io.render import load_joints, render_motion, save_contact_sheet

    total = time.perf_counter()
    if args.source is not None:
        caption = args.caption if args.caption is not None else _first_caption(args.source)
        joints, skel = load_joints(args.source)
        stem, what = args.source.stem, str(args.source)
    else:
        import numpy as np

        from dcmotion.io.outputs import motion_stem
        from dcmotion.motion import get_skeleton
        from dcmotion.motion.fit import fit_skeleton

        set_threads(args.threads)
        pipe = load_model(None)
        result = pipe(args.text, pipe.round_frames(DEMO_SECONDS * pipe.fps), seed=0)
        # the rigid skeleton every written motion shows (dcmotion.io.outputs)
        joints = fit_skeleton(result.features[0], fps=pipe.fps).joints.astype(np.float32)
        skel = get_skeleton(pipe.skeleton)
        caption = args.caption if args.caption is not None else args.text
        stem, what = motion_stem(0, args.text), f"generated from {args.text!r}, seed 0"
    print(
        f"{'motion':<14} {what}: {len(joints)} frames, skeleton {skel.name}, "
        f"caption {caption!r}  ({time.perf_counter() - total:.1f} s)"
    )
    steps = [
        ("joints", f"{stem}_joints.npy", lambda p: save_npy(p, joints)),
        ("animation", f"{stem}.gif", lambda p: render_motion(p, joints, skel, caption=caption)),
        (
            "contact sheet",
            f"{stem}_sheet.png",
            lambda p: save_contact_sheet(p, joints, skel, caption=caption),
        ),
    ]
    outputs = StagedOutputs(args.output, force=args.force)
    outputs.check([name for _, name, _ in steps])
    with outputs:
        for label, name, write in steps:
            start = time.perf_counter()
            write(outputs.path(name))
            print(f"{label:<14} {args.output / name}  ({time.perf_counter() - start:.1f} s)")
    print(f"{'done':<14} {time.perf_counter() - total:.1f} s")
    return 0


# --- prepare -------------------------------------------------------------------------------------
@command(
    "prepare",
    "convert mocap into a HumanML3D-format dataset folder",
    [
        arg(
            "source",
            choices=["bandai-namco", "bvh"],
            help="bandai-namco: the Bandai-Namco Research Motion dataset; bvh: any BVH folder "
            "with a captions file",
        ),
        arg(
            "src",
            type=Path,
            metavar="SRC",
            help="bandai-namco: folder with the .tar.xz archives or the unpacked parts; "
            "bvh: folder of .bvh files",
        ),
        arg("--out", type=Path, required=True, metavar="DIR", help="dataset folder to write"),
        arg(
            "--captions",
            type=Path,
            metavar="FILE",
            help="bvh: CSV or JSON with file, caption[, start, end, split]",
        ),
        arg(
            "--map",
            metavar="MAP.yaml",
            help="joint map to t2m: a YAML file or a shipped map's name (bandai_namco, t2m); "
            "bvh: required; bandai-namco: the shipped map by default",
        ),
        arg("--workers", type=int, default=None, help="processes (default: all cores)"),
        arg("--force", action="store_true", help="convert clips that are already complete"),
        arg(
            "--cache",
            type=Path,
            default=None,
            help="where archives are unpacked (default ~/.cache/dcmotion/bandai-namco)",
        ),
        arg("--seed", type=int, default=0, help="split seed"),
        arg(
            "--unseen",
            type=int,
            default=4,
            help="bandai-namco: content-style combinations held out as test_unseen",
        ),
    ],
)
def prepare(args: argparse.Namespace) -> int:
    """Convert every clip (in parallel, skipping complete ones), then write Mean/Std, the
    split files and a dataset card. Bad clips are reported with the reason and the others
    proceed; the exit status is 1 when any clip failed."""
    if args.workers is not None and args.workers < 1:
        raise CommandError(f"--workers {args.workers}: expected at least 1")
    from dcmotion.prepare.captions import load_tagger

    load_tagger()  # before any clip is converted: a missing `dcmotion[prepare]` is said at once
    start = time.perf_counter()
    if args.source == "bandai-namco":
        from dcmotion.prepare.bandai_namco import prepare_bandai_namco

        report = prepare_bandai_namco(
            args.src,
            args.out,
            map_path=args.map,
            cache=args.cache,
            workers=args.workers,
            force=args.force,
            unseen=args.unseen,
            seed=args.seed,
        )
    else:
        if args.captions is None or args.map is None:
            raise CommandError("prepare bvh needs --captions FILE and --map MAP.yaml")
        from dcmotion.prepare.bvh_folder import prepare_bvh_folder

        report = prepare_bvh_folder(
            args.src,
            args.captions,
            args.map,
            args.out,
            workers=args.workers,
            force=args.force,
            seed=args.seed,
        )
    print(report.summary())
    print(f"took {time.perf_counter() - start:.1f} s")
    return 0 if report.ok else 1


# --- export --------------------------------------------------------------------------------------
@command(
    "export",
    "write a t2m motion .npy (features or joints) as BVH, glTF binary (.glb) or FBX for Blender, "
    "game engines and other tools",
    [
        arg("file", type=Path, metavar="FILE.npy", help="features (T, 263) or joints (T, 22, 3)"),
        arg(
            "-o",
            "--output",
            type=Path,
            required=True,
            metavar="OUT.bvh|OUT.glb|OUT.fbx",
            help="the format follows the suffix; .fbx converts the .glb with Blender (headless), "
            "which must be installed",
        ),
        arg("--mean", type=Path, help="Mean.npy, if the features are normalised"),
        arg("--std", type=Path, help="Std.npy, if the features are normalised"),
        arg("--fps", type=_positive_float, default=None, help="frame rate (default 20)"),
        arg("--force", action="store_true", help="overwrite an existing output"),
    ],
)
def export(args: argparse.Namespace) -> int:
    """Metres, Y up, facing +Z: the rigid t2m skeleton fitted to the motion (bone lengths of the
    t2m target skeleton, planted feet from the features' contact channels), the same motion
    `generate` writes. Blender imports the BVH and the GLB at 1:1 scale with its default
    settings."""
    suffix = args.output.suffix.lower()
    _check_output(args.output, args.force, (".bvh", ".glb", ".fbx"))
    from dcmotion.io.blender import INSTALL_HINT, BlenderError, find_blender

    if suffix == ".fbx" and find_blender() is None:
        # a missing program, not a bad argument: exit 1
        print(
            f"dcmotion: error: {args.output}: FBX output converts through Blender, which was "
            f"not found: {INSTALL_HINT}",
            file=sys.stderr,
        )
        return 1
    try:
        return _export(args, suffix)
    except BlenderError as exc:
        if args.debug:
            raise
        print(f"dcmotion: error: {_one_line(exc)}", file=sys.stderr)
        return 1


def _export(args: argparse.Namespace, suffix: str) -> int:
    import numpy as np

    from dcmotion.io.bvh import write_bvh
    from dcmotion.io.gltf import write_glb
    from dcmotion.io.render import load_joints
    from dcmotion.motion.fit import fit_skeleton
    from dcmotion.motion.layout import feature_layout

    joints, skel = load_joints(args.file, "t2m", mean=args.mean, std=args.std)
    raw = np.load(args.file)  # checked by load_joints
    contacts = None
    if raw.ndim == 2:  # features: their contact channels pin planted feet
        channels = feature_layout("t2m")["foot_contact"]
        contacts = raw[:, channels].astype(np.float64)
        if args.mean is not None:
            contacts = (
                contacts * np.load(args.std)[channels].astype(np.float64)
                + np.load(args.mean)[channels]
            )
    rigid = fit_skeleton(joints, contacts, fps=args.fps)
    if suffix == ".bvh":
        write_bvh(args.output, rigid)
    elif suffix == ".glb":
        write_glb(args.output, rigid)
    else:
        import tempfile

        from dcmotion.io.blender import glb_to_fbx

        with tempfile.TemporaryDirectory(prefix="dcmotion-fbx-") as tmp:
            glb = Path(tmp) / f"{args.output.stem}.glb"
            write_glb(glb, rigid)
            glb_to_fbx(glb, args.output, rigid.fps)
    moved = np.linalg.norm(rigid.joints - joints, axis=-1)
    print(
        f"{suffix[1:]}  {args.output}  ({joints.shape[0]} frames, {skel.name}; rigid skeleton: "
        f"joints within {moved.max() * 100:.1f} cm of the file's, {moved.mean() * 100:.1f} cm "
        "on average)"
    )
    return 0


# --- train ---------------------------------------------------------------------------------------
@command(
    "train",
    "train a stage (tokenizer, ...) with a preset or config file; torchrun-ready",
    [
        arg(
            "stage",
            choices=TRAIN_STAGES,
            help="tokenizer (DC-VAE family), generator (masked structural tokens), ar "
            "(autoregressive baseline), length (length estimator), diffusion (residual "
            "diffusion), evaluator (T2M text-motion evaluator: movement autoencoder, then "
            "matching, into RUN/movement and RUN/matching)",
        ),
        arg(
            "--tokenizer",
            metavar="RUN",
            help="generator/ar/length/diffusion: the trained tokenizer run",
        ),
        arg(
            "--generator",
            metavar="RUN",
            help="diffusion: the structural generator run it will be used with (recorded)",
        ),
        arg(
            "--length",
            metavar="RUN",
            help="diffusion: the length estimator run it will be used with (recorded)",
        ),
        arg(
            "--config",
            default="cpu",
            metavar="PRESET|FILE.yaml",
            help="a preset (paper, cpu) or a YAML file (default: cpu)",
        ),
        arg("--data", metavar="DIR", help="HumanML3D-format dataset folder"),
        arg("--out", type=Path, required=True, metavar="RUN", help="run folder"),
        arg("--resume", action="store_true", help="continue the run in RUN where it stopped"),
        arg(
            "overrides",
            nargs="*",
            metavar="key=value",
            help="config overrides, anywhere after the stage, e.g. train.lr=2e-4 model.dim=128",
        ),
    ],
)
def train(args: argparse.Namespace) -> int:
    """Writes RUN/config.yaml, RUN/metrics.jsonl, RUN/tb (TensorBoard), RUN/last and RUN/best
    (safetensors + JSON checkpoints). Under `torchrun --nproc_per_node N` it trains with DDP;
    only rank 0 writes."""
    from dcmotion.app.stages import stage_registry
    from dcmotion.training.config import load_config
    from dcmotion.training.loop import fit

    config_cls, stage_cls = stage_registry()[args.stage]
    config = load_config(config_cls, args.stage, args.config, list(args.overrides))
    if args.data is not None:  # a path, not parsed as YAML
        config.data.dir = str(args.data)
    if args.tokenizer is not None:
        if not hasattr(config, "tokenizer"):
            raise CommandError("--tokenizer is for the generator, ar and length stages")
        config.tokenizer = str(args.tokenizer)
    for name in ("generator", "length"):
        value = getattr(args, name)
        if value is not None:
            if args.stage != "diffusion":
                raise CommandError(f"--{name} is for the diffusion stage")
            if not Path(value).exists():
                raise CommandError(f"{value}: no such {name} run")
            setattr(config, name, str(value))
    if config.data.dir is not None and not Path(config.data.dir).is_dir():
        raise CommandError(f"{config.data.dir}: no such dataset folder")
    # missing companion options are usage errors (exit 2), found before any model is built
    if getattr(config, "tokenizer", "") is None:
        raise CommandError(f"train {args.stage}: give --tokenizer RUN (a trained tokenizer)")
    if config.data.dir is None:
        raise CommandError(f"train {args.stage}: give --data DIR (a HumanML3D-format folder)")
    if args.stage == "evaluator":  # two phases: RUN/movement, then RUN/matching on it
        from dcmotion.evaluation.stage import train_evaluator

        result = train_evaluator(config, args.out, resume=args.resume)["matching"]
    else:
        result = fit(stage_cls(config), config, args.out, resume=args.resume)
    metrics = ", ".join(
        f"{k} {v:.4g}" for k, v in sorted(result.last_metrics.items()) if k.startswith("val/")
    )
    print(
        f"trained {args.stage}: {result.step} steps -> {args.out} (best {result.best}); {metrics}"
    )
    return 0


# --- tables --------------------------------------------------------------------------------------
@command(
    "tables",
    "train and evaluate every row of the paper's comparison and ablation tables (I, III-VI) "
    "and write each as Markdown",
    [
        arg(
            "names",
            nargs="+",
            metavar="TABLE",
            help="one or more of: "
            + "; ".join(f"{name}: {table.title}" for name, table in TABLES.items()),
        ),
        arg("--data", required=True, metavar="DIR", help="HumanML3D-format dataset folder"),
        arg(
            "--runs",
            type=Path,
            default=Path("runs/tables"),
            metavar="DIR",
            help="one run folder per job (finished jobs are reused, stopped ones resumed)",
        ),
        arg(
            "--out-dir",
            type=Path,
            default=Path("docs/results"),
            metavar="DIR",
            help="where TABLE.md goes (default docs/results)",
        ),
        arg("--workers", type=int, default=2, help="jobs at once, one torch thread each"),
        arg(
            "--steps",
            nargs="+",
            default=[],
            metavar="STAGE=N",
            help="steps per stage (default tokenizer=1000 generator=1000 ar=1000 diffusion=600)",
        ),
        arg("--preset", default="cpu", help="preset every job starts from (default cpu)"),
        arg("--replications", type=int, default=5, help="protocol replications per row"),
        arg("--mm-prompts", type=int, default=32, help="MultiModality prompts (T2M: 100)"),
        arg("--mm-repeats", type=int, default=10, help="MultiModality samples each (T2M: 30)"),
        arg("--mm-pairs", type=int, default=10, help="MultiModality pairs per prompt (T2M: 10)"),
        arg("--diversity-pairs", type=int, default=None, help="Diversity pairs (T2M: 300)"),
        arg(
            "--diffusion-steps",
            type=int,
            default=10,
            help="DDIM steps of every diffusion row (default 10, as the bundled model; the "
            "paper samples 50)",
        ),
        arg("--evaluator", default=None, metavar="RUN", help="evaluator run (default: bundled)"),
        arg("--split", default="test", help="split every row is evaluated on (default test)"),
        arg(
            "--held-out",
            default="test_unseen",
            metavar="SPLIT",
            help="also evaluate every row on this split when the dataset has it (default "
            "test_unseen, the held-out content-style combinations; 'none' skips)",
        ),
        arg(
            "--no-subsets",
            action="store_true",
            help="skip Table VI's long / complex subset evaluations",
        ),
        arg("--dry-run", action="store_true", help="print the jobs and their state, run nothing"),
        arg(
            "overrides",
            nargs="*",
            metavar="[STAGE:]key=value",
            help="overrides for every job, or for one stage's jobs",
        ),
    ],
)
def tables(args: argparse.Namespace) -> int:
    """See dcmotion.recipes.tables: the rows, the stand-ins and the shared budget. A
    reconstruction table (tokenizer_ablation) trains tokenizers only and scores each with
    `dcmotion evaluate --reconstruction`; the protocol options do not apply to it."""
    from dcmotion.recipes.tables import parse_overrides, parse_steps, run_tables

    try:
        steps = parse_steps(args.steps)
        overrides = parse_overrides(args.overrides)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    if not Path(args.data).is_dir():
        raise CommandError(f"{args.data}: no such dataset folder")
    for flag in ("replications", "mm_prompts", "mm_repeats", "mm_pairs", "diffusion_steps"):
        if getattr(args, flag) < 1:
            raise CommandError(f"--{flag.replace('_', '-')} {getattr(args, flag)}: expected >= 1")
    protocol = {
        "replications": args.replications,
        "mm_prompts": args.mm_prompts,
        "mm_repeats": args.mm_repeats,
        "mm_pairs": args.mm_pairs,
        "diffusion_steps": args.diffusion_steps,
    }
    if args.diversity_pairs is not None:
        protocol["diversity_pairs"] = args.diversity_pairs
    held_out = None
    if args.held_out != "none" and (Path(args.data) / f"{args.held_out}.txt").is_file():
        held_out = args.held_out
    parts = ["dcmotion tables", *args.names, f"--data {args.data}", f"--runs {args.runs}"]
    if args.preset != "cpu":
        parts.append(f"--preset {args.preset}")
    if args.split != "test":
        parts.append(f"--split {args.split}")
    if args.steps:
        parts.append("--steps " + " ".join(args.steps))
    if args.evaluator is not None:
        parts.append(f"--evaluator {args.evaluator}")
    # the T2M protocol's settings, unless every table is scored by reconstruction alone
    if any(TABLES[n].kind == "generation" for n in args.names if n in TABLES):
        parts += [
            f"--replications {args.replications}",
            f"--mm-prompts {args.mm_prompts}",
            f"--mm-repeats {args.mm_repeats}",
            f"--mm-pairs {args.mm_pairs}",
            f"--diffusion-steps {args.diffusion_steps}",
        ]
    parts += args.overrides
    try:
        written = run_tables(
            args.names,
            data=args.data,
            runs=args.runs,
            out_dir=args.out_dir,
            command=" ".join(parts),
            workers=args.workers,
            steps=steps,
            preset=args.preset,
            overrides=overrides,
            protocol=protocol,
            evaluator=args.evaluator,
            split=args.split,
            held_out=held_out,
            subsets=not args.no_subsets,
            dry_run=args.dry_run,
        )
    except (ValueError, RuntimeError) as exc:
        raise CommandError(str(exc)) from None
    for name, path in written.items():
        print(f"{name}: {path}")
    return 0


# --- serve ---------------------------------------------------------------------------------------
@command(
    "serve",
    "the web demo: generate and edit motions in a browser (Gradio, offline)",
    [
        arg(
            "--host",
            default="127.0.0.1",
            help="address to listen on (default 127.0.0.1, this machine only; 0.0.0.0 for the "
            "local network)",
        ),
        arg("--port", type=int, default=7860, help="port (default 7860)"),
        arg(
            "--model",
            type=Path,
            metavar="RUN",
            help="a pipeline folder, diffusion run or generator run (default: the bundled model)",
        ),
        arg("--threads", type=int, metavar="N", help="CPU threads for torch (default: torch's)"),
    ],
)
def serve(args: argparse.Namespace) -> int:
    """Loads the model once, prints the URL and serves until Ctrl-C; nothing is fetched from
    the internet. See dcmotion.app.serve."""
    from dcmotion.app.runtime import check_port

    model_or_default(args.model)
    check_port(args.host, args.port)  # before Gradio is imported: a bad port fails at once
    from dcmotion.app.serve import serve as run_server

    run_server(host=args.host, port=args.port, model=args.model, threads=args.threads)
    return 0


# --- generate ------------------------------------------------------------------------------------
def _read_prompts(path: Path) -> list[str]:
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise CommandError(f"{path}: no such prompts file") from None
    except UnicodeDecodeError as exc:
        raise CommandError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    prompts = [line.strip() for line in lines if line.strip() and not line.lstrip().startswith("#")]
    if not prompts:
        raise CommandError(f"{path}: no prompts (one per line; blank lines and # comments skipped)")
    return prompts


#: --precision of generate and evaluate (TextToMotion.__call__)
PRECISION_ARG = arg(
    "--precision",
    type=resolve_precision,
    choices=["float32", "bfloat16", "int8"],
    default="float32",
    metavar="{float32,bfloat16,int8,auto}",
    help="network arithmetic; auto: bfloat16 where the CPU computes it natively "
    "(AVX512-BF16 or AMX), else float32. bfloat16 changes the samples a "
    "little and is faster at large batches on such CPUs; int8 (CPU) stores the text "
    "encoder's and the token generator's weights in int8, faster for a few sentences "
    "(docs/performance.md)",
)

#: --format of generate and edit (dcmotion.io.outputs.VIDEO_FORMATS, not imported here: numpy)
FORMAT_ARG = arg(
    "--format",
    choices=["gif", "mp4", "none"],
    default="gif",
    help="animation format; none writes no animation (the fastest)",
)


@command(
    "generate",
    "generate motion from text: features and joints .npy, a GIF/MP4, a BVH and a JSON record",
    [
        arg("text", nargs="*", help="one or more prompts (or --prompts FILE)"),
        arg("--prompts", type=Path, metavar="FILE", help="a text file with one prompt per line"),
        arg(
            "--seconds",
            type=_positive_float,
            nargs="+",
            metavar="S",
            help="duration (default: drawn from the length estimator); with --sequence one "
            "duration per action",
        ),
        arg("--frames", type=int, metavar="T", help="duration in frames (instead of --seconds)"),
        arg(
            "--sequence",
            nargs="+",
            metavar="TEXT",
            help="one continuous motion of several actions in this order (with --seconds "
            "S1 S2 ...); see dcmotion.pipelines.editing.compose",
        ),
        arg("--num-samples", type=int, default=1, metavar="K", help="samples per prompt"),
        arg(
            "--seed",
            type=_seed,
            default=0,
            help="0 to 2**64 - 1; sample k of a prompt draws from its own stream of (seed, "
            "prompt, k), so it is the same motion whatever else is generated with it",
        ),
        arg(
            "--guidance",
            type=_guidance,
            default=None,
            help="token generator guidance scale, 0 to 100 (default: the model's; 3 bundled)",
        ),
        arg("--steps", type=int, default=10, help="masked generation steps S"),
        arg(
            "--temperature",
            type=_temperature,
            default=1.0,
            help="token sampling temperature (0 to 100)",
        ),
        arg("--diffusion-steps", type=int, default=None, help="DDIM steps (default: the model's)"),
        arg(
            "--diffusion-guidance",
            type=_guidance,
            default=None,
            help="the diffusion's guidance on the text (default: the model's; 1 bundled)",
        ),
        arg(
            "--contact-guidance",
            type=_contact_steps,
            default=None,
            metavar="N",
            help="gradient steps that refine the sampled residual so that planted feet hold, "
            "the root's path kept (default: the model's; 0: off; docs/diffusion.md, "
            "'Contact guidance')",
        ),
        arg(
            "--foot-cleanup",
            action="store_true",
            help="move the root so that planted feet do not slide (the pose is kept; the "
            "distance travelled can shrink; docs/diffusion.md, 'Sliding feet')",
        ),
        PRECISION_ARG,
        arg(
            "--model",
            type=Path,
            metavar="RUN",
            help="a pipeline folder, diffusion run or generator run (default: the bundled model)",
        ),
        arg(
            "-o",
            "--out",
            type=Path,
            default=Path("generated"),
            metavar="OUTDIR",
            help="output folder (default ./generated)",
        ),
        FORMAT_ARG,
        THREADS_ARG,
        arg("--force", action="store_true", help="overwrite existing outputs"),
    ],
)
def generate(args: argparse.Namespace) -> int:
    """Each sample depends only on its prompt, length, settings, seed and sample number (it
    draws from its own random stream, so the samples are generated in batches without changing
    any of them). All files appear together when every sample is done; an error or Ctrl-C
    leaves OUTDIR as it was."""
    if args.sequence:
        return _generate_sequence(args)
    if args.seconds is not None:
        if len(args.seconds) != 1:
            raise CommandError(
                f"--seconds takes one duration without --sequence, got {len(args.seconds)}"
            )
        args.seconds = args.seconds[0]
    prompts = list(args.text)
    if args.prompts is not None:
        prompts += _read_prompts(args.prompts)
    if not prompts:
        raise CommandError(
            'give a prompt, e.g. dcmotion generate "a person walks forward", or --prompts FILE'
        )
    for i, p in enumerate(prompts):
        if not p.strip():
            raise CommandError(f"prompt {i + 1} is empty; every prompt needs some text")
    if args.seconds is not None and args.frames is not None:
        raise CommandError("give --seconds or --frames, not both")
    if not 1 <= args.num_samples <= MAX_SAMPLES:
        raise CommandError(
            f"--num-samples must be at least 1 and at most {MAX_SAMPLES}, got {args.num_samples}"
        )
    if len(prompts) * args.num_samples > MAX_SAMPLES:
        raise CommandError(
            f"{len(prompts)} prompts x {args.num_samples} samples = "
            f"{len(prompts) * args.num_samples} motions; one run makes at most "
            f"{MAX_SAMPLES} (every file is kept until all are done): split the "
            "prompts over several runs"
        )
    if args.steps < 1:
        raise CommandError(f"--steps must be at least 1, got {args.steps}")
    model = model_or_default(args.model)

    from dcmotion.app.records import generation_record
    from dcmotion.io.outputs import StagedOutputs, motion_files, motion_stem, write_motion

    jobs = [(i, k, p) for i, p in enumerate(prompts) for k in range(args.num_samples)]
    stems = [motion_stem(i, p, k if args.num_samples > 1 else None) for i, k, p in jobs]
    # with several motions, the slow files of one are written in the background while the
    # next is fitted and written: the BVH and the GLB by a thread, the animation by a worker
    # process (its drawing holds the interpreter lock), on cores kept free for them
    background = 1 if len(jobs) > 1 else 0
    drawing = background if args.format != "none" else 0
    outputs = StagedOutputs(args.out, force=args.force, workers=background, processes=drawing)
    outputs.check([n for s in stems for n in motion_files(s, args.format).values()])

    start = time.perf_counter()
    outputs.start()  # the drawing process starts while the model loads
    try:
        set_threads(args.threads, reserve=background + drawing)
        pipe = load_model(args.model)
        if args.precision == "int8":  # converted with the loading, not in the first sentence
            pipe.int8_pipeline()
        load_s = time.perf_counter() - start
        pipe_fps = pipe.fps
        lo, hi = pipe.length_range
        frames = None
        if args.seconds is not None or args.frames is not None:
            raw = args.frames if args.frames is not None else args.seconds * pipe_fps
            frames = pipe.round_frames(raw)
            if not lo <= frames <= hi:
                what = f"{args.frames} frames" if args.frames is not None else f"{args.seconds} s"
                raise CommandError(
                    f"duration {what} is outside the model's range {lo}..{hi} frames "
                    f"({lo / pipe_fps:.1f}..{hi / pipe_fps:.1f} s at {pipe_fps:g} fps)"
                )
    except BaseException:
        outputs.stop()
        raise

    from tqdm import tqdm

    hashes = pipe.hashes()
    written = 0
    todo = list(zip(jobs, stems))
    with outputs:
        bar = tqdm(
            total=len(todo),
            desc="generate",
            unit="motion",
            disable=len(jobs) < 2 or not sys.stderr.isatty(),
        )
        # batches of GENERATE_BATCH samples: sample k of a prompt draws from its own stream of
        # (seed, prompt, k), so a batch gives the motions one-at-a-time calls give
        for first in range(0, len(todo), GENERATE_BATCH):
            chunk = todo[first : first + GENERATE_BATCH]
            t0 = time.perf_counter()
            result = pipe(
                [p for (_, _, p), _ in chunk],
                frames,
                seed=args.seed,
                samples=[k for (_, k, _), _ in chunk],
                guidance=args.guidance,
                steps=args.steps,
                temperature=args.temperature,
                diffusion_steps=args.diffusion_steps,
                diffusion_guidance=args.diffusion_guidance,
                foot_cleanup=args.foot_cleanup,
                contact_guidance=args.contact_guidance,
                precision=args.precision,
            )
            gen_s = time.perf_counter() - t0
            for b, ((_i, _k, prompt), stem) in enumerate(chunk):
                record = generation_record(prompt, result, model, hashes, gen_s, index=b)
                t1 = time.perf_counter()
                write_motion(
                    outputs,
                    stem,
                    result.features[b],
                    result.joints[b],
                    result.skeleton,
                    result.fps,
                    prompt,
                    record,
                    video=args.format,
                )
                written += 1
                bar.update()
                if len(jobs) < 2 or not sys.stderr.isatty():
                    n = result.lengths[b]
                    stages = ", ".join(f"{s} {v:.3f}" for s, v in result.timings.items())
                    batch = f" (a batch of {len(chunk)})" if len(chunk) > 1 else ""
                    files_s = (
                        "in the background"
                        if background
                        else f"in {time.perf_counter() - t1:.1f} s"
                    )
                    print(
                        f"{prompt!r}: {n} frames ({n / result.fps:.1f} s); generated in "
                        f"{gen_s:.2f} s{batch} ({stages} s); files written {files_s}"
                    )
                    for kind, name in motion_files(stem, args.format).items():
                        print(f"  {kind:<10} {args.out / name}")
        bar.close()
    print(
        f"wrote {written} motion(s) to {args.out}/ (model {model}, loaded in {load_s:.1f} s; "
        f"total {time.perf_counter() - start:.1f} s)"
    )
    return 0


def _sampling(args: argparse.Namespace) -> dict:
    return {
        "guidance": args.guidance,
        "steps": args.steps,
        "diffusion_steps": args.diffusion_steps,
        "diffusion_guidance": args.diffusion_guidance,
        "foot_cleanup": getattr(args, "foot_cleanup", False),
        "contact_guidance": getattr(args, "contact_guidance", None),
        "precision": getattr(args, "precision", "float32"),
    }


def _write_edit(
    args: argparse.Namespace, pipe, model: Path, result, stem: str, start: float, record: dict
) -> int:
    """Write one edited/composed motion like a generated one (staged, all or nothing)."""
    from dcmotion.app.records import edit_record
    from dcmotion.io.outputs import StagedOutputs, motion_files, write_motion

    outputs = StagedOutputs(args.out, force=args.force)
    outputs.check(list(motion_files(stem, args.format).values()))
    record = edit_record(result.text, result, pipe.skeleton, model, pipe.hashes(), **record)
    with outputs:
        write_motion(
            outputs,
            stem,
            result.features,
            result.joints,
            pipe.skeleton,
            result.fps,
            result.text,
            record,
            video=args.format,
        )
    for seg in result.segments:
        print(
            f"  {seg['start'] / result.fps:5.2f}-{seg['end'] / result.fps:5.2f} s  {seg['text']!r}"
        )
    for kind, name in motion_files(stem, args.format).items():
        print(f"  {kind:<10} {args.out / name}")
    print(
        f"wrote {result.joints.shape[0]} frames ({result.joints.shape[0] / result.fps:.1f} s) to "
        f"{args.out}/ in {time.perf_counter() - start:.1f} s"
    )
    return 0


def _generate_sequence(args: argparse.Namespace) -> int:
    from dcmotion.io.outputs import motion_stem
    from dcmotion.pipelines.editing import EditError, compose

    if args.text or args.prompts is not None or args.frames is not None:
        raise CommandError(
            "--sequence takes the actions itself; give no other prompt, --prompts or --frames"
        )
    if args.seconds is None or len(args.seconds) != len(args.sequence):
        got = 0 if args.seconds is None else len(args.seconds)
        raise CommandError(
            f"--sequence has {len(args.sequence)} actions but --seconds has {got} "
            "durations; give one duration per action"
        )
    for i, text in enumerate(args.sequence):
        if not text.strip():
            raise CommandError(f"action {i + 1} of --sequence is empty")
    model = model_or_default(args.model)
    start = time.perf_counter()
    stem = motion_stem(0, args.sequence[0]) + "_sequence"
    from dcmotion.io.outputs import StagedOutputs, motion_files

    StagedOutputs(args.out, force=args.force).check(list(motion_files(stem, args.format).values()))
    set_threads(args.threads)
    pipe = load_model(args.model)
    try:
        result = compose(
            pipe, list(args.sequence), list(args.seconds), seed=args.seed, **_sampling(args)
        )
    except EditError as exc:
        raise CommandError(str(exc)) from None
    return _write_edit(args, pipe, model, result, stem, start, {"sequence": list(args.sequence)})


# --- edit ----------------------------------------------------------------------------------------
@command(
    "edit",
    "edit a motion with text: regenerate time ranges, continue it, lead into it, fill the gap "
    "between two motions, or change the upper body",
    [
        arg(
            "inputs",
            nargs="+",
            metavar="SOURCE TEXT",
            help="the source motion (features or joints .npy, or a t2m .bvh) and the text; with "
            "--between only the text",
        ),
        arg(
            "--regenerate",
            nargs="+",
            metavar="A-B",
            default=[],
            help="time ranges in seconds to regenerate, e.g. 1.5-3.0 (several allowed)",
        ),
        arg(
            "--prefix", type=float, metavar="S", help="keep the first S seconds, generate the rest"
        ),
        arg("--suffix", type=float, metavar="S", help="keep the last S seconds, generate before"),
        arg(
            "--upper-body",
            action="store_true",
            help="regenerate spine, arms and head; legs and root trajectory follow the source",
        ),
        arg(
            "--between",
            nargs=2,
            type=Path,
            metavar=("A", "B"),
            help="in-betweening from the end of motion A to the start of motion B",
        ),
        arg(
            "--seconds",
            type=_positive_float,
            metavar="S",
            help="--between: the in-between's duration; --prefix/--suffix: the result's",
        ),
        arg("--seed", type=_seed, default=0, help="0 to 2**64 - 1"),
        arg(
            "--candidates",
            type=_int_in(1, 64),
            default=8,
            help="generated candidates per edited span (1 to 64)",
        ),
        arg(
            "--blend",
            type=_number_in(0.0, 60.0),
            default=0.5,
            metavar="S",
            help="seconds of blending inside each edited span at each seam",
        ),
        arg(
            "--guidance",
            type=_guidance,
            default=None,
            help="token generator guidance scale, 0 to 100 (default: the model's; 3 bundled)",
        ),
        arg("--steps", type=int, default=10, help="masked generation steps S"),
        arg("--diffusion-steps", type=int, default=None, help="DDIM steps (default: the model's)"),
        arg(
            "--diffusion-guidance",
            type=_guidance,
            default=None,
            help="the diffusion's guidance on the text (default: the model's; 1 bundled)",
        ),
        arg("--model", type=Path, metavar="RUN", help="pipeline folder (default: the bundled one)"),
        arg(
            "-o",
            "--out",
            type=Path,
            default=Path("edited"),
            metavar="OUTDIR",
            help="output folder (default ./edited)",
        ),
        FORMAT_ARG,
        THREADS_ARG,
        arg("--force", action="store_true", help="overwrite existing outputs"),
    ],
)
def edit(args: argparse.Namespace) -> int:
    """How edits work with DC-Motion's global tokens: see dcmotion.pipelines.editing."""
    from dcmotion.io.outputs import StagedOutputs, motion_files, motion_stem
    from dcmotion.pipelines.editing import EditError, inbetween, load_source
    from dcmotion.pipelines.editing import edit as edit_motion

    modes = [
        bool(args.regenerate),
        args.prefix is not None,
        args.suffix is not None,
        args.upper_body,
        args.between is not None,
    ]
    if sum(modes) != 1:
        raise CommandError(
            "choose one edit: --regenerate A-B, --prefix S, --suffix S, "
            "--upper-body or --between A B"
        )
    want = 1 if args.between is not None else 2
    if len(args.inputs) != want:
        usage = (
            'dcmotion edit --between A.npy B.npy "TEXT" --seconds S'
            if want == 1
            else 'dcmotion edit SOURCE "TEXT" ...'
        )
        raise CommandError(
            f"expected {want} positional argument(s) ({usage}), got "
            f"{len(args.inputs)}: {args.inputs}"
        )
    text = args.inputs[-1]
    if args.between is not None and args.seconds is None:
        raise CommandError("--between needs --seconds (the in-between's duration)")
    model = model_or_default(args.model)
    start = time.perf_counter()
    stem = motion_stem(0, text) + ("_between" if args.between is not None else "_edit")
    StagedOutputs(args.out, force=args.force).check(list(motion_files(stem, args.format).values()))
    sources = args.between if args.between is not None else [Path(args.inputs[0])]
    # a source that cannot be used is a runtime error (exit 1), checked before the model loads
    loaded = [load_source(p) for p in sources]
    try:
        set_threads(args.threads)
        pipe = load_model(args.model)
        common = dict(
            seed=args.seed, candidates=args.candidates, blend=args.blend, **_sampling(args)
        )
        if args.between is not None:
            result = inbetween(pipe, loaded[0], loaded[1], text, args.seconds, **common)
        else:
            result = edit_motion(
                pipe,
                loaded[0],
                text,
                regenerate=args.regenerate,
                prefix=args.prefix,
                suffix=args.suffix,
                upper_body=args.upper_body,
                seconds=args.seconds,
                **common,
            )
    except EditError as exc:
        raise CommandError(str(exc)) from None
    return _write_edit(
        args, pipe, model, result, stem, start, {"sources": [str(p) for p in sources]}
    )


# --- bundle --------------------------------------------------------------------------------------
@command(
    "bundle",
    "assemble trained stages into one self-contained pipeline folder (for --model, or shipping)",
    [
        arg(
            "--model",
            type=Path,
            metavar="RUN",
            help="a diffusion run (its tokenizer, generator and length runs come with it) or a "
            "generator run",
        ),
        arg("--tokenizer", type=Path, metavar="RUN", help="override or give the tokenizer run"),
        arg("--generator", type=Path, metavar="RUN", help="override or give the generator run"),
        arg("--diffusion", type=Path, metavar="RUN", help="override or give the diffusion run"),
        arg("--length", type=Path, metavar="RUN", help="override or give the length run"),
        arg("--out", type=Path, required=True, metavar="DIR", help="pipeline folder to write"),
        arg("--half", action="store_true", help="store weights in float16 (half the size)"),
        arg(
            "--sampling-steps",
            type=int,
            metavar="S",
            help="the bundled diffusion's default DDIM steps (default: as trained)",
        ),
        arg(
            "--guidance",
            type=float,
            metavar="G",
            help="the bundled token generator's default guidance on the text (default: as "
            "trained, 4; the shipped model uses 3)",
        ),
        arg(
            "--diffusion-guidance",
            type=float,
            metavar="G",
            help="the bundled diffusion's default guidance on the text (default: as trained, "
            "2.5; the shipped model uses 1)",
        ),
        arg(
            "--contact-guidance",
            type=_contact_steps,
            metavar="N",
            help="the bundled diffusion's default contact-guidance steps on the sampled "
            "residual (default: as trained, 0)",
        ),
        arg(
            "--smoothing",
            type=float,
            metavar="SIGMA",
            help="the bundled tokenizer's Gaussian filter on decoded motion, in frames "
            "(default: as trained; the shipped model uses 1)",
        ),
        arg(
            "--metrics",
            type=Path,
            action="append",
            default=[],
            metavar="EVAL.json",
            help="a `dcmotion evaluate --json` file of this model, reported with its command in "
            'the model card (repeatable; default: the card says "not evaluated")',
        ),
        arg("--force", action="store_true", help="replace DIR if it exists"),
    ],
)
def bundle(args: argparse.Namespace) -> int:
    """Copies each stage's best checkpoint (no training state) and the dataset card, records
    every hash in DIR/pipeline.json and writes the model card DIR/README.md (training data and
    steps, licence, intended use, metrics, limits); no file names an absolute path.
    `dcmotion generate --model DIR` loads it."""
    from dcmotion.pipelines import bundle_pipeline, resolve_stages
    from dcmotion.pipelines.card import load_evaluation
    from dcmotion.training.checkpoint import load_checkpoint

    for flag, value in (
        ("--smoothing", args.smoothing),
        ("--guidance", args.guidance),
        ("--diffusion-guidance", args.diffusion_guidance),
    ):
        if value is not None and not (math.isfinite(value) and 0 <= value <= 100):
            raise CommandError(f"{flag} {value}: expected a finite number in [0, 100]")
    if args.sampling_steps is not None and not 1 <= args.sampling_steps <= 1000:
        raise CommandError(f"--sampling-steps {args.sampling_steps}: expected 1 to 1000")
    stages = dict(resolve_stages(args.model)) if args.model is not None else {}
    for name in ("tokenizer", "generator", "diffusion", "length"):
        if getattr(args, name) is not None:
            stages[name] = getattr(args, name)
    if "tokenizer" not in stages:
        raise CommandError("give --model RUN or --tokenizer RUN (and the other stages)")
    evaluations = [load_evaluation(path) for path in args.metrics]  # checked before any work
    tokenizer = load_checkpoint(stages["tokenizer"], weights=False)
    # the dataset the tokenizer was trained on, or the card of the bundle it comes from
    card = tokenizer.extra.get("dataset")
    card = card if card and Path(card).is_dir() else None
    if card is None and (tokenizer.path.parent / "dataset" / "dataset.json").is_file():
        card = tokenizer.path.parent / "dataset"
    out = bundle_pipeline(
        args.out,
        stages,
        half=args.half,
        dataset_card=card,
        force=args.force,
        sampling_steps=args.sampling_steps,
        sampling_guidance=args.diffusion_guidance,
        token_guidance=args.guidance,
        output_smoothing=args.smoothing,
        contact_guidance=args.contact_guidance,
        evaluations=evaluations,
    )
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    print(
        f"bundled {', '.join(stages)} -> {out} ({size / 2**20:.1f} MiB"
        f"{', float16' if args.half else ''})"
    )
    return 0


# --- evaluate ------------------------------------------------------------------------------------
@command(
    "evaluate",
    "score a model with the T2M protocol (FID, R-precision, MM-Dist, Diversity, MModality)",
    [
        arg(
            "--model",
            type=Path,
            metavar="RUN",
            help="pipeline folder or diffusion/generator run (default: the bundled model); "
            "without it and with --real-only only the Real row is computed",
        ),
        arg("--data", type=Path, required=True, metavar="DIR", help="HumanML3D-format dataset"),
        arg("--split", default="test", help="split to evaluate on (default test)"),
        arg("--replications", type=int, default=20, help="protocol replications (default 20)"),
        arg(
            "--evaluator",
            type=Path,
            metavar="RUN",
            help="our trained evaluator (a `train evaluator` run; default: the bundled one)",
        ),
        arg(
            "--official-evaluator",
            type=Path,
            metavar="DIR",
            help="the official T2M evaluator folder (checkpoints/t2m) instead of ours",
        ),
        arg("--glove", type=Path, metavar="DIR", help="GloVe folder for --official-evaluator"),
        arg(
            "--lengths",
            choices=["gt", "predicted", "both"],
            default="gt",
            help="generate at the ground-truth lengths, the estimator's, or both",
        ),
        arg("--mm-prompts", type=int, default=100, help="MultiModality prompts (T2M: 100)"),
        arg("--mm-repeats", type=int, default=30, help="MultiModality samples each (T2M: 30)"),
        arg("--mm-pairs", type=int, default=10, help="MultiModality pairs per prompt (T2M: 10)"),
        arg("--diversity-pairs", type=int, default=300, help="Diversity pairs (T2M: 300)"),
        arg(
            "--guidance",
            type=_guidance,
            default=None,
            help="token generator guidance scale, 0 to 100 (default: the model's)",
        ),
        arg("--steps", type=int, default=10),
        arg("--diffusion-steps", type=int, default=None),
        arg(
            "--diffusion-guidance",
            type=_guidance,
            default=None,
            help="the diffusion's guidance on the text (default: the model's; 1 bundled)",
        ),
        arg(
            "--contact-guidance",
            type=_contact_steps,
            default=None,
            metavar="N",
            help="contact-guidance steps on each sampled residual (generate's "
            "--contact-guidance; default: the model's)",
        ),
        arg(
            "--foot-cleanup",
            action="store_true",
            help="score the motion after the planted-feet root correction (generate's "
            "--foot-cleanup)",
        ),
        PRECISION_ARG,
        arg("--name", default="DC-Motion", help="row name in the table"),
        arg("--real-only", action="store_true", help="score the real data alone (no model)"),
        arg(
            "--reconstruction",
            action="store_true",
            help="score a tokenizer run's reconstruction instead (MPJPE in mm, reconstruction "
            "FID, feature L1, codebook usage: Table III's columns); --model is the run",
        ),
        arg(
            "--subset",
            choices=["long", "complex"],
            default=None,
            help="score only long entries (>= 6 s) or complex ones (a caption with >= 2 verbs), "
            "Table VI's subsets",
        ),
        arg(
            "--seed",
            type=_int_in(0, 2**31 - 1),
            default=0,
            help="0 to 2**31 - 1 (the protocol derives one seed per replication and batch)",
        ),
        arg("--json", type=Path, metavar="OUT.json", help="write the full result here"),
        arg("--table", type=Path, metavar="OUT.md", help="write the Markdown table here"),
        arg(
            "--threads",
            type=int,
            metavar="N",
            help="CPU threads for torch (per worker; with --workers, default 1)",
        ),
        arg(
            "--workers",
            type=int,
            default=1,
            metavar="W",
            help="processes the replications are shared among (each loads the model; the "
            "result is the same as one process's)",
        ),
        arg("--force", action="store_true", help="overwrite --json / --table"),
    ],
)
def evaluate(args: argparse.Namespace) -> int:
    """Mean +- 95% confidence interval over the replications, a Real row, in the layout of the
    paper's Table I; the protocol's numbers are recorded in the JSON."""
    for path, suffix in ((args.json, (".json",)), (args.table, (".md",))):
        if path is not None:
            _check_output(path, args.force, suffix)
    if not args.data.is_dir():
        raise CommandError(f"{args.data}: no such dataset folder")
    if args.workers < 1:
        raise CommandError(f"--workers must be at least 1, got {args.workers}")
    if args.replications < 1:
        raise CommandError(f"--replications must be at least 1, got {args.replications}")
    from dcmotion.app.evaluate import evaluate as run_evaluation

    return run_evaluation(args)


if __name__ == "__main__":
    sys.exit(main())
