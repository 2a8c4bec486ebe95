"""Render the editing examples of docs/editing.md: a regenerated range, a continuation, an
in-between, an upper-body edit and a three-action sequence, with the bundled model.

    .venv/bin/python tools/editing_gallery.py SOURCE.npy --out docs/clips/editing

SOURCE: t2m joints (T, 22, 3), e.g. a real walk of the prepared Bandai-Namco test split
(new_joints/dataset-1_walk_feminine_002.npy). Writes one GIF and one contact sheet per example
and examples.json (segments, seam costs, the worst frame-to-frame step at each seam).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("source", type=Path)
    ap.add_argument("--out", type=Path, default=Path("docs/clips/editing"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    from dcmotion.app.assets import default_model
    from dcmotion.io.render import render_motion, save_contact_sheet
    from dcmotion.pipelines import TextToMotion
    from dcmotion.pipelines.editing import compose, edit, inbetween, load_source

    pipe = TextToMotion.from_pretrained(default_model())
    src = load_source(args.source)
    name = args.source.stem
    b = src[60:].copy()
    b[..., 0] += 1.5  # the second motion starts 1.5 m to the side
    examples = {
        "regenerate": (
            f"{name}, 1.5-4.0 s regenerated: 'a person raises both hands.'",
            lambda: edit(
                pipe, src, "a person raises both hands.", regenerate=[(1.5, 4.0)], seed=args.seed
            ),
        ),
        "prefix": (
            f"{name}, first 2 s kept, then 'a person runs forward.'",
            lambda: edit(
                pipe, src, "a person runs forward.", prefix=2.0, seconds=6.0, seed=args.seed
            ),
        ),
        "inbetween": (
            f"{name} 0-2 s, 3 s in-between 'a person walks to the right.', then the "
            "walk from 3 s, moved 1.5 m to the side",
            lambda: inbetween(
                pipe, src[:40], b, "a person walks to the right.", 3.0, seed=args.seed
            ),
        ),
        "upper_body": (
            f"{name}, upper body: 'a person waves with both hands.'",
            lambda: edit(
                pipe, src, "a person waves with both hands.", upper_body=True, seed=args.seed
            ),
        ),
        "sequence": (
            "walk forward 3 s / wave with the right hand 3 s / turn left 2 s",
            lambda: compose(
                pipe,
                [
                    "a person walks forward.",
                    "a person waves with the right hand.",
                    "a person turns left.",
                ],
                [3.0, 3.0, 2.0],
                seed=args.seed,
            ),
        ),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    record = {}
    for key, (caption, run) in examples.items():
        res = run()
        steps = np.linalg.norm(np.diff(res.joints, axis=0), axis=-1).max(-1)
        seams = sorted(
            {
                s
                for seg in res.segments
                for s in (seg["start"], seg["end"])
                if 0 < s < len(res.joints)
            }
        )
        render_motion(args.out / f"{key}.gif", res.joints, "t2m", caption=caption, fps=res.fps)
        frames = np.linspace(0, len(res.joints) - 1, 8).round().astype(int).tolist()
        save_contact_sheet(
            args.out / f"{key}.png", res.joints, "t2m", frames=frames, caption=caption
        )
        record[key] = {
            "caption": caption,
            "frames": len(res.joints),
            "segments": res.segments,
            "seam_max_step_m": {str(s): round(float(steps[s - 1]), 4) for s in seams},
            "max_step_m_elsewhere": round(float(np.delete(steps, [s - 1 for s in seams]).max()), 4),
        }
        print(key, record[key])
    (args.out / "examples.json").write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
