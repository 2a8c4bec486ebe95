"""Generate prompts with a trained pipeline, save contact sheets, and print what moved.

Usage:
    .venv/bin/python tools/prompt_check.py --model RUN --out docs/clips/generated [--seconds 6]
        [--gif] [--seed 0] ["prompt" ...]

For every prompt: a contact sheet `<stem>.png` (and with --gif the animation), and one line of
measurements from the joints: root distance travelled and its forward/lateral split (metres, in
the first frame's heading), the heading change (degrees, + = left), the highest wrist above the
head (metres; > 0 means a raised hand) for each hand, and the foot-skating ratio. These are
what a person looking at the clip checks: did it walk, turn, raise the named hand.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

DEFAULT_PROMPTS = [
    "a person walks forward.",
    "a person walks forward and turns left.",
    "a person walks forward and turns right.",
    "a person walks backwards.",
    "a person runs forward energetically.",
    "a person raises the right hand.",
    "a person raises both hands.",
    "an elderly person waves with the left hand.",
    "a feminine person waves both hands.",
    # content-style combinations held out of training (test_unseen)
    "a person walks forward sadly.",
    "a masculine person runs forward.",
    "an exhausted person raises the left hand.",
    "a youthful person waves the right hand.",
]


def measure(joints: np.ndarray, fps: float) -> dict[str, float]:
    from dcmotion.evaluation.physical import foot_skating
    from dcmotion.motion.skeleton import get_skeleton

    sk = get_skeleton("t2m")
    idx = {n: i for i, n in enumerate(sk.joint_names)}
    root = joints[:, 0]
    # HumanML3D's facing direction: up x (right hip - left hip)
    hips = joints[0, idx["right_hip"]] - joints[0, idx["left_hip"]]
    fwd = np.cross(np.array([0.0, 1.0, 0.0]), hips)  # y up: the facing direction
    fwd[1] = 0
    fwd /= np.linalg.norm(fwd) + 1e-9
    left = np.cross(np.array([0.0, 1.0, 0.0]), fwd)
    disp = root[-1] - root[0]

    def heading(t):
        h = joints[t, idx["right_hip"]] - joints[t, idx["left_hip"]]
        f = np.cross(np.array([0.0, 1.0, 0.0]), h)
        return np.arctan2(f[0], f[2])

    turn = np.degrees(np.angle(np.exp(1j * (heading(-1) - heading(0)))))
    head_y = joints[:, idx["head"], 1]
    out = {
        "travel_m": float(np.linalg.norm(np.diff(root[:, [0, 2]], axis=0), axis=1).sum()),
        "forward_m": float(disp @ fwd),
        "lateral_m": float(disp @ left),
        "turn_deg": float(turn),
        "left_wrist_over_head_m": float((joints[:, idx["left_wrist"], 1] - head_y).max()),
        "right_wrist_over_head_m": float((joints[:, idx["right_wrist"], 1] - head_y).max()),
        "skate_ratio": float(foot_skating(joints, fps=fps)["skate_ratio"]),
    }
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("prompts", nargs="*")
    ap.add_argument("--model", required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gif", action="store_true")
    args = ap.parse_args()
    from dcmotion.io.outputs import motion_stem
    from dcmotion.io.render import render_motion, save_contact_sheet
    from dcmotion.pipelines import TextToMotion

    pipe = TextToMotion.from_pretrained(args.model)
    prompts = args.prompts or DEFAULT_PROMPTS
    frames = int(round(args.seconds * 20 / 4)) * 4
    args.out.mkdir(parents=True, exist_ok=True)
    for i, prompt in enumerate(prompts):
        res = pipe(prompt, frames, seed=args.seed)
        joints = res.joints[0]
        stem = motion_stem(i, prompt)
        save_contact_sheet(args.out / f"{stem}.png", joints, "t2m", frames=6, caption=prompt)
        if args.gif:
            render_motion(args.out / f"{stem}.gif", joints, "t2m", caption=prompt)
        m = measure(joints, res.fps)
        print(f"{prompt:45s} " + "  ".join(f"{k} {v:+.2f}" for k, v in m.items()), flush=True)


if __name__ == "__main__":
    main()
