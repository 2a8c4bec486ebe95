"""Prompts outside the training labels: do they run, and is the motion physically plausible?

    .venv/bin/python tools/unseen_prompts.py --data ~/.cache/dcmotion/datasets/bandai-namco \
        --out docs/results/unseen_prompts.md --sheets docs/clips/unseen

For every prompt of benchmarks/prompts/outside_labels.txt (or --prompts FILE): `--samples`
motions with the bundled model (or --model) at the length estimator's length, the physical
plausibility metrics of dcmotion.evaluation.physical (foot-skate ratio, ground penetration and
floating in metres, jerk in m/s^3), the root distance travelled and the heading change; the same
metrics for the real clips of the test split (--data) as the reference. Writes a Markdown table
and, with --sheets, a contact sheet per prompt of the first sample.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]


def _metrics(joints: np.ndarray, fps: float) -> dict[str, float]:
    from dcmotion.evaluation.physical import floating, foot_skating, ground_penetration, jerk

    root = joints[:, 0, [0, 2]]
    return {
        "skate_ratio": foot_skating(joints, fps=fps)["skate_ratio"],
        "penetration_m": ground_penetration(joints),
        "floating_m": floating(joints),
        "jerk": jerk(joints, fps=fps),
        "travel_m": float(np.linalg.norm(np.diff(root, axis=0), axis=-1).sum()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--prompts", type=Path, default=REPO / "benchmarks/prompts/outside_labels.txt")
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--data", type=Path, default=None, help="dataset for the real reference row")
    ap.add_argument("--samples", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--sheets", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    from dcmotion.app.assets import default_model
    from dcmotion.io.files import atomic_write_text
    from dcmotion.io.outputs import motion_stem
    from dcmotion.io.render import save_contact_sheet
    from dcmotion.pipelines import TextToMotion

    prompts = [
        ln.strip()
        for ln in args.prompts.read_text().splitlines()
        if ln.strip() and not ln.startswith("#")
    ]
    model = args.model or default_model()
    pipe = TextToMotion.from_pretrained(model)
    keys = ["skate_ratio", "penetration_m", "floating_m", "jerk", "travel_m"]
    rows, allm = [], []
    for i, prompt in enumerate(prompts):
        out = pipe([prompt] * args.samples, None, seed=i)
        per = [_metrics(np.asarray(j, np.float64), out.fps) for j in out.joints]
        assert all(np.isfinite(np.asarray(j)).all() for j in out.joints), prompt
        mean = {k: float(np.mean([p[k] for p in per])) for k in keys}
        allm += per
        rows.append((prompt, [int(n) for n in out.lengths], mean))
        if args.sheets is not None:
            args.sheets.mkdir(parents=True, exist_ok=True)
            j = out.joints[0]
            save_contact_sheet(
                args.sheets / f"{motion_stem(i, prompt)}.png",
                j,
                "t2m",
                frames=np.linspace(0, len(j) - 1, 6).round().astype(int).tolist(),
                caption=prompt,
            )
        print(prompt, rows[-1][1], {k: round(v, 3) for k, v in mean.items()}, flush=True)
    real = None
    if args.data is not None:
        from dcmotion.data import HumanML3DFolder

        folder = HumanML3DFolder(args.data)
        names = folder.split_path("test").read_text().split()
        real_m = [
            _metrics(np.load(args.data / "new_joints" / f"{n}.npy").astype(np.float64), 20.0)
            for n in names
        ]
        real = {k: float(np.mean([m[k] for m in real_m])) for k in keys}
    overall = {k: float(np.mean([m[k] for m in allm])) for k in keys}
    home = lambda p: str(p).replace(str(Path.home()), "~", 1)  # noqa: E731
    fmt = lambda m: " | ".join(f"{m[k]:.3f}" if k != "jerk" else f"{m[k]:.1f}" for k in keys)  # noqa: E731
    lines = [
        "# Prompts outside the training labels",
        "",
        f"Command: `.venv/bin/python tools/unseen_prompts.py --data {home(args.data)} --out "
        f"{args.out}"
        + (f" --sheets {args.sheets}" if args.sheets else "")
        + (f" --model {home(args.model)}" if args.model else "")
        + "`",
        "",
        ("The bundled model" if args.model is None else f"Model `{home(args.model)}`")
        + f"; {args.samples} samples per prompt (seeds fixed), lengths from the "
        f"length estimator; one torch thread, {platform.machine()} CPU, "
        f"written {time.strftime('%Y-%m-%d', time.gmtime())}. Every prompt ran "
        "without an error and gave finite motion. Metrics (dcmotion.evaluation.physical): "
        "foot-skate ratio (GMD), ground penetration and floating (m), jerk (m/s³), root "
        "distance travelled (m); means over the samples.",
        "",
        "| prompt | frames | skate ratio | penetration m | floating m | jerk | travel m |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    if real is not None:
        lines.append(f"| **real test clips** ({len(names)}) | - | {fmt(real)} |")
    lines.append(f"| **all prompts** ({len(allm)} motions) | - | {fmt(overall)} |")
    for prompt, lengths, mean in rows:
        lines.append(f"| {prompt} | {', '.join(map(str, lengths))} | {fmt(mean)} |")
    text = "\n".join(lines) + "\n"
    if args.out is not None:
        atomic_write_text(args.out, text)
    print(text)


if __name__ == "__main__":
    main()
