"""How far the legs carry the body: the stride / root ratio of walks, real, reconstructed and
generated, and plots of the toes (docs/diffusion.md, "Sliding feet").

The ratio is the root's path length after `remove_foot_sliding` (the distance the planted feet
account for) over its path length before: about 1 for real walking, lower when the body glides
further than the legs step.

    python tools/feet_check.py --data ~/.cache/dcmotion/datasets/bandai-namco \
        [--model RUN] [--plots docs/clips] [--seeds 4] [--tokenizers RUN ...] [--no-generate]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from dcmotion.app.assets import default_model
from dcmotion.evaluation.physical import foot_skating
from dcmotion.motion import features_to_joints, get_skeleton
from dcmotion.motion.contact import remove_foot_sliding
from dcmotion.pipelines import TextToMotion

PROMPTS = [
    "a person walks forward.",
    "someone walks slowly in a straight line.",
    "a person walks forward and turns left.",
]
SETTINGS = {
    "default": {},
    "guidance 2": {"guidance": 2.0},
    "guidance 7": {"guidance": 7.0},
    "temperature 0.7": {"temperature": 0.7},
    "diffusion guidance 1": {"diffusion_guidance": 1.0},
    "diffusion guidance 5": {"diffusion_guidance": 5.0},
    "20 masked steps": {"steps": 20},
}
FRAMES = 120


def path_length(joints: np.ndarray) -> float:
    """Horizontal path length of the root of (T, J, 3) joints, metres."""
    return float(np.linalg.norm(np.diff(joints[:, 0, [0, 2]], axis=0), axis=1).sum())


def stride_ratio(features: np.ndarray) -> float:
    before = path_length(features_to_joints(features))
    return path_length(features_to_joints(remove_foot_sliding(features))) / max(before, 1e-6)


def reconstruct(tokenizer, features: np.ndarray) -> np.ndarray:
    x = tokenizer.normalizer.normalize(torch.from_numpy(features).float())[None]
    lengths = torch.tensor([len(features)])
    with torch.no_grad():
        out = tokenizer.decode(tokenizer.encode(x, lengths).latent, lengths)[0]
    return tokenizer.normalizer.denormalize(out).numpy()


def plot_toes(panels: list[tuple[str, np.ndarray]], out: Path, fps: float) -> None:
    """Forward position and height of both toes (and the root) for each (title, joints)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    skel = get_skeleton("t2m")
    toes = (skel.foot_joints_left[1], skel.foot_joints_right[1])
    fig, axes = plt.subplots(2, len(panels), figsize=(6 * len(panels), 6), squeeze=False)
    for col, (title, joints) in enumerate(panels):
        t = np.arange(len(joints)) / fps
        top, bottom = axes[0, col], axes[1, col]
        for toe, name in zip(toes, ("left toe", "right toe")):
            top.plot(t, joints[:, toe, 2], label=name)
            bottom.plot(t, joints[:, toe, 1])
        top.plot(t, joints[:, 0, 2], "k--", label="root")
        top.set_title(f"{title}: forward position (m)")
        top.legend()
        bottom.set_title("toe height (m)")
        bottom.set_xlabel("s")
    fig.tight_layout()
    fig.savefig(out, dpi=70)
    print(f"wrote {out}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="the prepared dataset folder")
    parser.add_argument("--model", type=Path, default=None, help="default: the bundled model")
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--plots", type=Path, default=None, help="folder for the toe plots")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--tokenizers",
        type=Path,
        nargs="*",
        default=[],
        help="more tokenizer runs whose reconstructions to measure",
    )
    parser.add_argument("--no-generate", action="store_true", help="reconstructions only")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    pipe = TextToMotion.from_pretrained(args.model or default_model())
    tokenizer = pipe.tokenizer.float()

    walks = [i for i in (args.data / "test.txt").read_text().split() if "_walk" in i]
    clips = [
        np.load(args.data / "new_joint_vecs" / f"{c}.npy")[: tokenizer.config.max_len - 4]
        for c in walks
    ]
    skate = [foot_skating(features_to_joints(f), fps=pipe.fps)["skate_ratio"] for f in clips]
    print(
        f"| real test walks ({len(walks)}) | {np.mean([stride_ratio(f) for f in clips]):.2f} "
        f"| {np.mean(skate):.2f} | |"
    )
    from dcmotion.tokenizer.stage import load_tokenizer

    for name, tok in [("the model's tokenizer", tokenizer)] + [
        (str(run), load_tokenizer(run).eval()) for run in args.tokenizers
    ]:
        recon = [reconstruct(tok, f) for f in clips]
        skate = [foot_skating(features_to_joints(r), fps=pipe.fps)["skate_ratio"] for r in recon]
        print(
            f"| reconstruction by {name} | {np.mean([stride_ratio(r) for r in recon]):.2f} | "
            f"{np.mean(skate):.2f} | |",
            flush=True,
        )
    if args.no_generate:
        return

    print("| generated, setting | stride / root | skate ratio | smaller toe lift (cm) |")
    from dcmotion.generators.masked import MaskedStructuralGenerator

    masked = isinstance(pipe.generator, MaskedStructuralGenerator)
    for label, kw in SETTINGS.items():
        if "steps" in kw and not masked:  # a left-to-right generator has no masked steps
            continue
        ratios, skates, lifts = [], [], []
        for seed in range(args.seeds):
            out = pipe(PROMPTS, [FRAMES] * len(PROMPTS), seed=seed, **kw)
            for f, j in zip(out.features, out.joints):
                ratios.append(stride_ratio(f))
                skates.append(foot_skating(j, fps=pipe.fps)["skate_ratio"])
                lifts.append(np.ptp(j[:, [10, 11], 1], axis=0).min() * 100)
        print(
            f"| {label} | {np.mean(ratios):.2f} | {np.mean(skates):.2f} | {np.mean(lifts):.1f} |",
            flush=True,
        )

    if args.plots is not None:
        args.plots.mkdir(parents=True, exist_ok=True)
        clip = (
            next(c for c in walks if "walk_normal" in c)
            if any("walk_normal" in c for c in walks)
            else walks[0]
        )
        f = np.load(args.data / "new_joint_vecs" / f"{clip}.npy")[:FRAMES]
        plot_toes(
            [
                (f"real {clip}", features_to_joints(f)),
                ("tokenizer reconstruction", features_to_joints(reconstruct(tokenizer, f))),
            ],
            args.plots / "feet_real_and_reconstructed_walk.png",
            pipe.fps,
        )
        raw = pipe(PROMPTS[0], FRAMES, seed=0)
        clean = pipe(PROMPTS[0], FRAMES, seed=0, foot_cleanup=True)
        plot_toes(
            [("generated", raw.joints[0]), ("--foot-cleanup", clean.joints[0])],
            args.plots / "feet_generated_walk.png",
            pipe.fps,
        )


if __name__ == "__main__":
    main()
