"""Where quality is lost between the data and a generated motion: the quality ladder.

Each rung decodes a motion a different way and is scored with the same T2M protocol (FID,
R-precision, MM-Dist against the real test clips; ground-truth lengths), plus the physical
numbers a user sees: foot-skate ratio, stride / root of walks and the bone-length error.

    rung            decoder input                                  what it isolates
    recon z         z = E(x) of the real clip                      the tokenizer's ceiling
    true z_q        C[y], y the real clip's tokens                 the codebook
    true z_q + r~   C[y] + r~/s, r~ sampled given y and the text   the diffusion on true structure
    gen z_q         C[y~], y~ from the generator                   the generator
    gen z_q + r~    C[y~] + r~/s (the pipeline, Algorithm 1)       train/sample mismatch
    RUNG (rigid)    RUNG's features made rigid, the root kept       non-rigid joints

Stride / root is the root's path after `remove_foot_sliding` over its path before, averaged
over the clips whose caption says "walk" (about 1 for real walks, lower when the body glides
further than its feet step). Bone-length error: |bone - the skeleton's bone| over every frame and
bone of the joints recovered from the features (`features_to_joints`), in millimetres.

    python tools/ladder.py --data ~/.cache/dcmotion/datasets/bandai-namco [--model DIR] \\
        [--replications 5] [--diffusion-steps 10] [--json ladder.json] [--table ladder.md]

`--tokenizer RUN` scores a tokenizer checkpoint (a training run's folder or its `best`) in place
of the model's own, on the rungs that need no generator ("recon z", "true z_q" and their rigid
forms): a tokenizer's ceiling, measured before a generator is trained on it.

The generated rungs sample the tokens with the pipeline's defaults; `--guidance`, `--steps`,
`--temperature` and `--topk` set the token sampler instead (as `dcmotion generate` does).
`--residual-scale L` decodes C[y] + L r~ / s in the rungs with a sampled residual (1: the
method; 0: the tokens alone), to see whether the residual helps in proportion.
`--contact-guidance N[:W=V,...]` refines every sampled residual with N steps of contact guidance
and any weights given by name (`dcmotion.diffusion.guidance.parse_guidance`; default: the
model's).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

BASE_RUNGS = ("real", "recon z", "true z_q", "true z_q + r~", "gen z_q", "gen z_q + r~")
RIGID = " (rigid)"  # suffix: the rung's features made rigid (dcmotion.motion.rigid_features)
RUNGS = BASE_RUNGS + tuple(r + RIGID for r in BASE_RUNGS if r != "real")
#: The rungs a tokenizer alone decodes (`--tokenizer`).
TOKENIZER_RUNGS = ("real", "recon z", "true z_q", "recon z" + RIGID, "true z_q" + RIGID)


def bone_errors_mm(joints: np.ndarray, skeleton) -> np.ndarray:
    """|bone length - the skeleton's| (T * (J - 1),) mm for joints (T, J, 3) in its units."""
    from dcmotion.motion.kinematics import bone_length_error

    err = bone_length_error(torch.from_numpy(np.asarray(joints, dtype=np.float64)), skeleton)
    return (err.abs() * (1000.0 * skeleton.unit_scale)).numpy().ravel()


def path_length(joints: np.ndarray) -> float:
    """Horizontal path length (m) of the root of (T, J, 3) joints."""
    return float(np.linalg.norm(np.diff(joints[:, 0, [0, 2]], axis=0), axis=1).sum())


class Recorder:
    """Wraps a rung's `generate` to collect the physical numbers of what it returns."""

    def __init__(self, fn, skeleton_name: str) -> None:
        from dcmotion.motion import get_skeleton

        self.fn, self.skeleton_name = fn, skeleton_name
        self.skeleton = get_skeleton(skeleton_name)
        self.bones: list[np.ndarray] = []
        self.strides: list[float] = []

    def __call__(self, captions, lengths, seed, sources):
        from dcmotion.motion import features_to_joints
        from dcmotion.motion.contact import remove_foot_sliding

        feats, joints = self.fn(captions, lengths, seed, sources)
        for caption, f, j in zip(captions, feats, joints):
            self.bones.append(bone_errors_mm(j, self.skeleton).astype(np.float32))
            if "walk" in caption.lower():
                planted = features_to_joints(
                    remove_foot_sliding(f, self.skeleton_name), self.skeleton_name
                )
                self.strides.append(path_length(np.asarray(planted)) / max(path_length(j), 1e-6))
        return feats, joints

    def summary(self) -> dict[str, float]:
        bones = np.concatenate(self.bones)
        return {
            "stride_root": float(np.mean(self.strides)) if self.strides else float("nan"),
            "walk_clips": len(self.strides),
            "bone_mean_mm": float(bones.mean()),
            "bone_p95_mm": float(np.percentile(bones, 95)),
            "bone_max_mm": float(bones.max()),
        }


def make_rungs(
    pipe,
    diffusion_steps: int | None,
    diffusion_guidance: float | None,
    sampler: dict | None = None,
    contact=None,
):
    """{rung: generate(captions, lengths, seed, sources) -> (features, joints)}; `sampler`:
    the token sampler's settings (guidance, steps, temperature, topk) for the generated rungs;
    `contact`: contact guidance on every sampled residual, steps or a `ContactGuidance` (None:
    the model's default)."""
    from dcmotion.diffusion.guidance import guide_residual
    from dcmotion.diffusion.schedule import ddim_sample
    from dcmotion.motion import features_to_joints, rigid_features
    from dcmotion.pipelines import TextToMotion

    tok = pipe.tokenizer
    norm = tok.normalizer
    tokens_only = TextToMotion(
        tok, pipe.text_encoder, pipe.generator, None, pipe.length_estimator, device=pipe.device
    )
    guidance = diffusion_guidance
    if pipe.diffusion is not None and guidance is None:
        guidance = pipe.diffusion.config.noise.sampling_guidance
    if pipe.diffusion is not None and pipe.diffusion.config.target == "residual":
        contact = pipe.resolve_contact_guidance(contact)

    def encode(sources, lengths):
        width = max(lengths)
        x = torch.zeros(len(sources), width, sources[0].shape[1])
        for i, s in enumerate(sources):
            x[i, : len(s)] = norm.normalize(torch.from_numpy(s).float())
        frames = torch.tensor(lengths)
        return tok.encode(x, frames), frames

    def finish(features_norm, lengths):
        feats = norm.denormalize(features_norm.float())
        out_f = [feats[i, :n].numpy().astype(np.float32) for i, n in enumerate(lengths)]
        return out_f, [np.asarray(features_to_joints(f, pipe.skeleton)) for f in out_f]

    @torch.no_grad()
    def real(captions, lengths, seed, sources):
        return sources, [np.asarray(features_to_joints(s, pipe.skeleton)) for s in sources]

    @torch.no_grad()
    def recon(captions, lengths, seed, sources):
        enc, frames = encode(sources, lengths)
        return finish(tok.decode(enc.latent, frames), lengths)

    @torch.no_grad()
    def true_zq(captions, lengths, seed, sources):
        enc, frames = encode(sources, lengths)
        return finish(tok.decode_tokens(enc.tokens, frames), lengths)

    @torch.no_grad()
    def true_zq_r(captions, lengths, seed, sources):
        enc, frames = encode(sources, lengths)
        d = pipe.diffusion
        cond = pipe.text_encoder.encode(list(captions)).pooled
        units = frames // d.config.unit_length
        structure = enc.prototype if d.config.uses_structure else None

        def eps_fn(x_t, t):
            return d.guided_eps(x_t, t, cond, structure, units, None, guidance)

        shape = (len(captions), d.config.num_tokens, d.config.in_dim)
        r = (
            ddim_sample(
                eps_fn,
                shape,
                d.config.noise,
                steps=diffusion_steps,
                generator=torch.Generator().manual_seed(int(seed)),
            )
            * d.target_std
        )
        if contact is not None and contact.steps:
            r = guide_residual(tok, enc.tokens, frames, r, contact)
        return finish(tok.decode_tokens(enc.tokens, frames, r), lengths)

    def generated(model):
        def fn(captions, lengths, seed, sources):
            out = model(
                list(captions),
                list(lengths),
                seed=seed,
                diffusion_steps=diffusion_steps,
                diffusion_guidance=guidance if model.diffusion is not None else None,
                **({"contact_guidance": contact} if model.has_residual else {}),
                **(sampler or {}),
            )
            return out.features, out.joints

        return fn

    def rigid(fn):
        def wrapped(captions, lengths, seed, sources):
            feats, _ = fn(captions, lengths, seed, sources)
            out_f = [rigid_features(f, pipe.skeleton) for f in feats]
            return out_f, [np.asarray(features_to_joints(f, pipe.skeleton)) for f in out_f]

        return wrapped

    rungs = {"real": real, "recon z": recon, "true z_q": true_zq, "gen z_q": generated(tokens_only)}
    if pipe.diffusion is not None and pipe.diffusion.config.target == "residual":
        rungs["true z_q + r~"] = true_zq_r
        rungs["gen z_q + r~"] = generated(pipe)
    rungs.update({name + RIGID: rigid(fn) for name, fn in rungs.items() if name != "real"})
    return {name: rungs[name] for name in RUNGS if name in rungs}


def format_ladder(rows: dict[str, dict]) -> str:
    head = (
        "| rung | FID ↓ | R@1 ↑ | MM-Dist ↓ | skate ratio ↓ | stride / root → 0.98 | "
        "bone error p95 mm |"
    )
    lines = [head, "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, r in rows.items():
        m = r["summary"]["Model"]
        p = r["physical"]

        def ci(key, fmt):
            return f"{m[key]['mean']:{fmt}}±{m[key]['ci95']:{fmt}}"

        lines.append(
            f"| {name} | {ci('fid', '.3f')} | {ci('r_precision_top1', '.3f')} | "
            f"{ci('mm_dist', '.3f')} | {m['skate_ratio']['mean']:.3f} | "
            f"{p['stride_root']:.2f} | {p['bone_p95_mm']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    from dcmotion.app.assets import default_evaluator, default_model
    from dcmotion.evaluation.stage import load_evaluator, load_evaluator_vectorizer
    from dcmotion.evaluation.t2m import ProtocolConfig, evaluate_model
    from dcmotion.io.files import atomic_write_text
    from dcmotion.pipelines import TextToMotion

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="the prepared dataset folder")
    parser.add_argument("--model", type=Path, default=None, help="default: the bundled model")
    parser.add_argument(
        "--tokenizer",
        type=Path,
        default=None,
        help="score this tokenizer checkpoint instead of the model's (rungs without a generator)",
    )
    parser.add_argument("--evaluator", type=Path, default=None, help="default: the bundled one")
    parser.add_argument("--split", default="test")
    parser.add_argument("--replications", type=int, default=5)
    parser.add_argument("--diffusion-steps", type=int, default=None)
    parser.add_argument("--diffusion-guidance", type=float, default=None)
    parser.add_argument("--guidance", type=float, default=None, help="token guidance")
    parser.add_argument("--steps", type=int, default=None, help="masked token steps")
    parser.add_argument("--temperature", type=float, default=None)
    parser.add_argument("--topk", type=int, default=None)
    parser.add_argument("--residual-scale", type=float, default=1.0)
    parser.add_argument(
        "--contact-guidance",
        default=None,
        metavar="N[:W=V,...]",
        help="contact-guidance steps on each sampled residual, and any weights by name, e.g. "
        "10:bones=0 (default: the model's)",
    )
    parser.add_argument("--rungs", nargs="*", default=None, help=f"a subset of {list(RUNGS)}")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--table", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    model = args.model or default_model()
    pipe = TextToMotion.from_pretrained(model)
    if args.tokenizer is not None:
        from dcmotion.tokenizer.stage import load_tokenizer

        pipe.tokenizer = load_tokenizer(args.tokenizer)
    pipe.tokenizer.float()
    if pipe.diffusion is not None and args.residual_scale != 1.0:
        if pipe.diffusion.config.target != "residual":
            parser.error("--residual-scale needs a residual diffusion")
        pipe.diffusion.target_std.mul_(args.residual_scale)  # r~ = sample * target_std
    evaluator = load_evaluator(args.evaluator or default_evaluator())
    vectorizer = load_evaluator_vectorizer(evaluator)
    sampler = {
        k: getattr(args, k)
        for k in ("guidance", "steps", "temperature", "topk")
        if getattr(args, k) is not None
    }
    contact = None
    if args.contact_guidance is not None:
        from dcmotion.diffusion.guidance import parse_guidance

        try:
            contact = parse_guidance(args.contact_guidance)
        except ValueError as error:
            parser.error(str(error))
    rungs = make_rungs(pipe, args.diffusion_steps, args.diffusion_guidance, sampler, contact)
    if args.tokenizer is not None:  # the model's generator and diffusion fit its own codebook
        rungs = {k: v for k, v in rungs.items() if k in TOKENIZER_RUNGS}
    if args.rungs:
        unknown = sorted(set(args.rungs) - set(rungs))
        if unknown:
            parser.error(f"unknown rungs {unknown}; this model has {list(rungs)}")
        rungs = {k: v for k, v in rungs.items() if k in args.rungs}
    config = ProtocolConfig(replications=args.replications, mm_prompts=0, lengths="gt")
    rows = {}
    for name, fn in rungs.items():
        t0 = time.perf_counter()
        rec = Recorder(fn, pipe.skeleton)
        result = evaluate_model(
            rec, evaluator, vectorizer, args.data, args.split, config, source_conditioned=True
        )
        rows[name] = {
            "summary": result["summary"],
            "physical": rec.summary(),
            "seconds": time.perf_counter() - t0,
        }
        m = result["summary"]["Model"]
        print(
            f"{name}: FID {m['fid']['mean']:.3f} R@1 {m['r_precision_top1']['mean']:.3f} "
            f"{rec.summary()} ({time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
    table = format_ladder(rows)
    print(table)
    record = {
        "model": str(model),
        "tokenizer": None if args.tokenizer is None else str(args.tokenizer),
        "split": args.split,
        "replications": args.replications,
        "diffusion_steps": args.diffusion_steps,
        "sampler": sampler,
        "contact_guidance": args.contact_guidance,
        "residual_scale": args.residual_scale,
        "rows": rows,
    }
    if args.json:
        atomic_write_text(args.json, json.dumps(record, indent=2) + "\n")
    if args.table:
        atomic_write_text(args.table, table)


if __name__ == "__main__":
    main()
