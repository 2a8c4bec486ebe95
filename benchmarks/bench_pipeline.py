"""Generation time per stage of the whole pipeline, for DC-Motion and its variants.

Usage:
    .venv/bin/python benchmarks/bench_pipeline.py [--model RUN] [--threads N] [--ddim 50 10] \\
        [--precision float32|bfloat16|int8] [--token-steps S] [--compile]
    .venv/bin/python benchmarks/bench_pipeline.py --steps-sweep RUN --data DIR
    .venv/bin/python benchmarks/bench_pipeline.py --compare-compiled MODEL --data DIR \
        [--captions 64]

Timing (default): every variant runs in its own process (so its peak RSS is its own) with the
`cpu` preset's sizes and untrained weights (speed does not depend on the weights): DC-Motion
(masked tokens + residual diffusion), full-latent diffusion (no tokens, the same denoiser on z),
VQ-only (tokens, no diffusion), and DC-Motion with the `paper` preset's sizes. One sentence of
196 frames (median of 7 runs after a warm-up) and a batch of 32 (median of 3), split by stage,
with DDIM at 50 steps (the paper) and at 10. With --model RUN the trained pipeline is timed too.

--steps-sweep: how few DDIM steps the residual needs. On the validation split, the residual is
drawn from noise given the clip's true structure z_q and caption, decoded, and compared with the
clip (MPJPE, mm), for 1..50 steps, next to z_q alone and to the true residual.

--compare-compiled: do compiled token steps (`TextToMotion.generate(compiled=True)`) draw the
uncompiled steps' tokens? The first caption of each of the first --captions test clips, seed 0,
196 frames, the model's guidance, in one batch, float32 and with int8 weights: how many
captions get the same N tokens, and the fraction of tokens that agree.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time

import torch

VARIANTS = ["dc-motion", "full-latent", "vq-only", "dc-motion-paper"]


def _pipeline(variant: str):
    from dcmotion.diffusion import ResidualDenoiser
    from dcmotion.diffusion.stage import DiffusionStageConfig
    from dcmotion.generators import MaskedStructuralGenerator
    from dcmotion.generators.stage import MaskedStageConfig
    from dcmotion.motion import Normalizer
    from dcmotion.pipelines import TextToMotion
    from dcmotion.text import load_text_encoder
    from dcmotion.tokenizer.model import Tokenizer
    from dcmotion.tokenizer.stage import TokenizerConfig
    from dcmotion.training.config import load_config

    preset = "paper" if variant.endswith("paper") else "cpu"
    torch.manual_seed(0)
    tk = load_config(TokenizerConfig, "tokenizer", preset).model
    norm = Normalizer(mean=torch.zeros(263).numpy(), std=torch.ones(263).numpy(), skeleton="t2m")
    tokenizer = Tokenizer(tk, norm)
    enc = load_text_encoder("minilm")
    g = load_config(MaskedStageConfig, "generator", preset).model
    g.num_codes, g.num_tokens, g.cond_dim = tk.num_codes, tk.num_tokens, enc.dim
    generator = MaskedStructuralGenerator(g)
    d = load_config(DiffusionStageConfig, "diffusion", preset).model
    d.latent_dim, d.num_tokens, d.cond_dim = tk.dim, tk.num_tokens, enc.dim
    if variant == "full-latent":
        d.target, d.condition = "latent", "text"
    diffusion = ResidualDenoiser(d)
    diffusion.register_buffer("target_std", torch.ones(()))
    if variant == "vq-only":
        diffusion = None
    if variant == "full-latent":
        generator = None
    return TextToMotion(tokenizer, enc, generator, diffusion)


def _time(
    pipe,
    batch: int,
    steps: int | None,
    repeats: int,
    precision: str = "float32",
    token_steps: int | None = None,
    compiled: bool = False,
) -> dict:
    texts = ["a person walks forward and waves with the right hand"] * batch
    settings = dict(diffusion_steps=steps, precision=precision, compiled=compiled)
    if token_steps is not None:
        settings["steps"] = token_steps
    pipe(texts, [196] * batch, seed=0, **settings)  # warm-up (and compilation, with compiled)
    totals, stages = [], []
    for r in range(repeats):
        t0 = time.perf_counter()
        out = pipe(texts, [196] * batch, seed=r, **settings)
        totals.append(time.perf_counter() - t0)
        stages.append(out.timings)
    keys = stages[0].keys()
    return {
        "total_s": statistics.median(totals),
        **{k: statistics.median(s[k] for s in stages) for k in keys},
    }


def run_variant(
    variant: str,
    threads: int,
    model: str | None,
    precision: str = "float32",
    ddim: tuple[int, ...] = (50, 10),
    token_steps: int | None = None,
    compiled: bool = False,
) -> dict:
    torch.set_num_threads(threads)
    if variant == "trained":
        from dcmotion.pipelines import TextToMotion

        pipe = TextToMotion.from_pretrained(model)
    else:
        pipe = _pipeline(variant)
    result = {"variant": variant, "threads": threads, "precision": precision, "compiled": compiled}
    for steps in ddim if pipe.diffusion is not None else (None,):
        tag = f"ddim{steps}" if steps else "no-diffusion"
        result[f"b1_{tag}"] = _time(pipe, 1, steps, 7, precision, token_steps, compiled)
        result[f"b32_{tag}"] = _time(pipe, 32, steps, 3, precision, token_steps, compiled)
    result["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    params = {
        name: sum(p.numel() for p in m.parameters())
        for name, m in (
            ("tokenizer", pipe.tokenizer),
            ("generator", pipe.generator),
            ("diffusion", pipe.diffusion),
        )
        if m is not None
    }
    result["parameters"] = params
    return result


def compare_compiled(model: str, data: str, captions: int) -> None:
    from dcmotion.data.folder import HumanML3DFolder
    from dcmotion.pipelines import TextToMotion
    from dcmotion.seeding import sample_generators

    folder = HumanML3DFolder(data)
    texts = [folder.read_captions(n)[0].caption for n in folder.read_split("test")[:captions]]
    pipe = TextToMotion.from_pretrained(model)
    for name, p in [("float32", pipe), ("int8", pipe.int8_pipeline())]:
        cond = p.text_encoder.encode(texts).pooled
        guidance = p.default_guidance

        def draw(compiled, p=p, cond=cond, guidance=guidance):
            gens = sample_generators(0, texts, [0] * len(texts))
            return p.generator.generate(
                cond, [196] * len(texts), guidance=guidance, generator=gens, compiled=compiled
            )

        eager, compiled = draw(False), draw(True)
        same = int((eager == compiled).all(dim=1).sum())
        agree = float((eager == compiled).float().mean())
        print(f"{name}: {same} of {len(texts)} captions with the same tokens; {agree:.1%} agree")


def steps_sweep(run: str, data: str) -> None:
    from dcmotion.data import Text2MotionDataset, collate
    from dcmotion.diffusion.schedule import ddim_sample
    from dcmotion.evaluation.metrics import mpjpe_sum as mpjpe
    from dcmotion.pipelines import TextToMotion

    pipe = TextToMotion.from_pretrained(run)
    tok, d = pipe.tokenizer, pipe.diffusion
    ds = Text2MotionDataset(data, "val", tok.normalizer, max_motion_length=196, seed=12345)
    ds.set_epoch(0)
    items = [ds[i] for i in range(len(ds))]
    rows = {}
    for steps in (None, 0, 1, 2, 3, 5, 10, 20, 50):
        total, frames = 0.0, 0
        g = torch.Generator().manual_seed(0)
        t0 = time.perf_counter()
        for start in range(0, len(items), 64):
            batch = collate(items[start : start + 64], trim=True)
            with torch.no_grad():
                enc = tok.encode(batch.motion, batch.lengths)
                mask = tok.mask_from_lengths(batch.lengths, batch.motion.shape[1])
                if steps is None:
                    r = enc.residual
                elif steps == 0:
                    r = None
                else:
                    cond = pipe.text_encoder.encode(list(batch.captions)).pooled
                    units = batch.lengths // d.config.unit_length
                    r = (
                        ddim_sample(
                            lambda x, t: d.guided_eps(x, t, cond, enc.prototype, units, None, 2.5),
                            tuple(enc.residual.shape),
                            d.config.noise,
                            steps=steps,
                            generator=g,
                        )
                        * d.target_std
                    )
                recon = tok.decode_tokens(enc.tokens, batch.lengths, r)
                s, n = mpjpe(tok.joints(recon), tok.joints(batch.motion), mask)
            total, frames = total + s, frames + n
        name = {None: "true residual", 0: "z_q alone"}.get(steps, f"DDIM {steps} steps")
        rows[name] = (1000 * total / frames, time.perf_counter() - t0)
        print(
            f"{name:16s} MPJPE {rows[name][0]:6.1f} mm   ({rows[name][1]:.1f} s for "
            f"{len(items)} clips)",
            flush=True,
        )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model")
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--variant", help=argparse.SUPPRESS)
    ap.add_argument(
        "--precision",
        choices=["float32", "bfloat16", "int8"],
        default="float32",
        help="the pipeline's network arithmetic (TextToMotion.__call__)",
    )
    ap.add_argument(
        "--only", metavar="VARIANT", help="time this variant alone ('trained' with --model)"
    )
    ap.add_argument(
        "--ddim",
        type=int,
        nargs="+",
        default=[50, 10],
        metavar="S",
        help="DDIM step counts to time (default 50 10)",
    )
    ap.add_argument(
        "--token-steps",
        type=int,
        default=None,
        metavar="S",
        help="masked-generator steps (default: the model's own, 10 in the bundle)",
    )
    ap.add_argument(
        "--compile",
        action="store_true",
        help="compile the left-to-right generator's token steps (TextToMotion.generate's "
        "compiled; timed after the warm-up that compiles them)",
    )
    ap.add_argument("--steps-sweep", metavar="RUN")
    ap.add_argument("--compare-compiled", metavar="MODEL")
    ap.add_argument("--captions", type=int, default=64, help="with --compare-compiled")
    ap.add_argument("--data")
    args = ap.parse_args()
    if args.steps_sweep:
        steps_sweep(args.steps_sweep, args.data)
        return
    if args.compare_compiled:
        compare_compiled(args.compare_compiled, args.data, args.captions)
        return
    if args.variant:
        print(
            json.dumps(
                run_variant(
                    args.variant,
                    args.threads,
                    args.model,
                    args.precision,
                    tuple(args.ddim),
                    args.token_steps,
                    args.compile,
                )
            )
        )
        return
    variants = VARIANTS + (["trained"] if args.model else [])
    if args.only:
        variants = [args.only]
    token_steps = args.token_steps or "the model's"
    print(
        f"threads {args.threads}; 196 frames; {args.precision}; {token_steps} token steps; "
        f"{'compiled' if args.compile else 'eager'} token steps; medians (s)"
    )
    for v in variants:
        cmd = [
            sys.executable,
            __file__,
            "--variant",
            v,
            "--threads",
            str(args.threads),
            "--precision",
            args.precision,
            "--ddim",
            *map(str, args.ddim),
        ]
        if args.token_steps is not None:
            cmd += ["--token-steps", str(args.token_steps)]
        if args.compile:
            cmd.append("--compile")
        if args.model:
            cmd += ["--model", args.model]
        res = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
        print(f"\n{v}: peak RSS {res['peak_rss_mib']:.0f} MiB, parameters {res['parameters']}")
        for key, t in res.items():
            if key.startswith("b"):
                stages = "  ".join(f"{k} {val:.3f}" for k, val in t.items() if k != "total_s")
                print(f"  {key:18s} total {t['total_s']:.3f}   {stages}")


if __name__ == "__main__":
    main()
