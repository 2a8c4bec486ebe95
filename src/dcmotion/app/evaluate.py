"""`dcmotion evaluate`: load the evaluator and the model, run the T2M protocol, write the results.

The protocol itself (`dcmotion.evaluation.t2m.evaluate_model`) takes a `generate` callable and
knows nothing of the model; this module builds that callable from a model folder, and shares the
replications among processes: replication w, w + W, w + 2W, ... runs in worker w, each with its
own seed, so W processes give the same numbers as one.
"""

from __future__ import annotations

import argparse
import json
import time

from dcmotion.app.assets import default_evaluator, model_or_default
from dcmotion.app.runtime import UsageError, set_threads

__all__ = ["evaluate", "evaluate_reconstruction", "evaluate_part"]


def evaluate(args: argparse.Namespace) -> int:
    """`dcmotion evaluate` once its arguments are checked: the T2M protocol (or, with
    --reconstruction, a tokenizer's Table III numbers), printed as Markdown and written to
    --json / --table; the replications are shared among --workers processes."""
    from dcmotion.evaluation.t2m import format_table, merge_results
    from dcmotion.io.files import atomic_write_text

    if args.reconstruction:
        return evaluate_reconstruction(args)
    start = time.perf_counter()
    workers = min(args.workers, args.replications)
    if workers == 1:
        parts = [evaluate_part(vars(args), None)]
    else:  # replications w, w + W, w + 2W, ... in worker w: each replication has its own seed
        import multiprocessing

        plain = {k: v for k, v in vars(args).items() if k != "handler"}
        jobs = [(plain, list(range(w, args.replications, workers))) for w in range(workers)]
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            parts = pool.starmap(evaluate_part, jobs)
    seconds = time.perf_counter() - start
    model, evaluator_name = parts[0]["model"], parts[0]["evaluator"]
    results = {
        mode: merge_results(
            [p["results"][mode] for p in parts], seconds=None if workers == 1 else seconds
        )
        for mode in parts[0]["results"]
    }
    rows = {}
    for mode, result in results.items():
        rows.setdefault("Real", result["summary"]["Real"])
        if "Model" in result["summary"]:
            label = "GT lengths" if mode == "gt" else "predicted lengths"
            rows[f"{args.name} ({label})"] = result["summary"]["Model"]
    protocol = next(iter(results.values()))["protocol"]
    subset = f" ({args.subset} subset)" if args.subset else ""
    title = (
        f"{args.split} split{subset} of {args.data.name}, {args.replications} replications, "
        f"{evaluator_name}"
    )
    table = (
        format_table(rows, title)
        + "\n"
        + format_table(rows, "Physical plausibility", physical=True)
    )
    print(table)
    if workers > 1:
        print(f"{args.replications} replications in {workers} processes: {seconds:.0f} s")
    if args.json is not None:
        data = {
            "command": getattr(args, "argv", None),
            "model": model,
            "evaluator": evaluator_name,
            "protocol": protocol,
            "rows": rows,
            "runs": {m: r["replications"] for m, r in results.items()},
            "seconds": sum(r["seconds"] for r in results.values()) if workers == 1 else seconds,
            "workers": workers,
        }
        atomic_write_text(args.json, json.dumps(data, indent=2) + "\n")
    if args.table is not None:
        atomic_write_text(args.table, table)
    return 0


def evaluate_reconstruction(args: argparse.Namespace) -> int:
    """`evaluate --reconstruction`: one tokenizer run's Table III numbers, printed as a one-row
    table and written to --json {"model", "evaluator", "protocol", "reconstruction"}."""
    from dcmotion.io.files import atomic_write_text
    from dcmotion.io.markdown import markdown_table
    from dcmotion.tokenizer.reconstruction import RECONSTRUCTION_COLUMNS
    from dcmotion.tokenizer.reconstruction import evaluate_reconstruction as reconstruction_metrics

    if args.model is None:
        raise UsageError("--reconstruction needs --model RUN (a `dcmotion train tokenizer` run)")
    set_threads(args.threads)
    evaluator, name = None, "none"
    source = args.evaluator if args.evaluator is not None else default_evaluator()
    if source is not None:
        from dcmotion.evaluation.stage import load_evaluator

        evaluator, name = load_evaluator(source), f"dcmotion evaluator {source}"
    metrics = reconstruction_metrics(args.model, args.data, args.split, evaluator)
    present = [c for c in RECONSTRUCTION_COLUMNS if c[0] in metrics]
    row = [args.model, *(format(metrics[k], f) for k, _, f in present)]
    print("\n".join(markdown_table(["tokenizer", *(c[1] for c in present)], [row])))
    if args.json is not None:
        record = {
            "model": str(args.model),
            "evaluator": name,
            "protocol": {"kind": "reconstruction", "split": args.split},
            "reconstruction": metrics,
        }
        atomic_write_text(args.json, json.dumps(record, indent=2) + "\n")
    return 0


def evaluate_part(options: dict, only: list[int] | None) -> dict:
    """Load the evaluator and the model and run the protocol's replications `only` (None: all)
    for every length mode: {"model", "evaluator", "results": {mode: evaluate_model result}}.
    A module-level function of plain arguments, so that `--workers` processes can run it."""
    from dcmotion.evaluation.t2m import ProtocolConfig, evaluate_model

    args = argparse.Namespace(**options)
    set_threads(1 if args.threads is None and only is not None else args.threads)
    if args.official_evaluator is not None:
        from dcmotion.evaluation.models import load_official_evaluator
        from dcmotion.evaluation.words import GloveVectorizer

        if args.glove is None:
            raise UsageError("--official-evaluator needs --glove DIR (its word vectors)")
        evaluator = load_official_evaluator(args.official_evaluator)
        vectorizer = GloveVectorizer(args.glove)
        evaluator_name = f"official T2M evaluator {args.official_evaluator}"
    else:
        from dcmotion.evaluation.stage import load_evaluator, load_evaluator_vectorizer

        source = args.evaluator if args.evaluator is not None else default_evaluator()
        if source is None:
            raise UsageError(
                "no evaluator: pass --evaluator RUN (dcmotion train evaluator) or "
                "--official-evaluator DIR --glove DIR"
            )
        evaluator = load_evaluator(source)
        vectorizer = load_evaluator_vectorizer(evaluator)
        evaluator_name = f"dcmotion evaluator {source}"
    if evaluator.normalizer is None:
        raise ValueError("the evaluator has no normalisation statistics (mean.npy / std.npy)")

    generate = None
    model = None
    diffusion_steps, diffusion_guidance = args.diffusion_steps, args.diffusion_guidance
    guidance = args.guidance
    contact = args.contact_guidance
    if not args.real_only:
        from dcmotion.pipelines import TextToMotion

        model = model_or_default(args.model)
        pipe = TextToMotion.from_pretrained(model)
        if args.precision == "int8":
            pipe.int8_pipeline()
        if guidance is None:  # the model's default, named in the record
            guidance = pipe.default_guidance
        if pipe.diffusion is not None:  # the model's defaults, named in the record
            noise = pipe.diffusion.config.noise
            diffusion_steps = noise.sampling_steps if diffusion_steps is None else diffusion_steps
            if diffusion_guidance is None:
                diffusion_guidance = noise.sampling_guidance
        contact = pipe.resolve_contact_guidance(contact).steps  # the model's default when not given

        def generate(captions, lengths, seed):
            out = pipe(
                captions,
                lengths,
                seed=seed,
                guidance=guidance,
                steps=args.steps,
                diffusion_steps=diffusion_steps,
                diffusion_guidance=diffusion_guidance,
                foot_cleanup=args.foot_cleanup,
                contact_guidance=contact,
                precision=args.precision,
            )
            return out.features, out.joints

    modes = ["gt", "predicted"] if args.lengths == "both" else [args.lengths]
    results = {}
    for mode in modes:
        config = ProtocolConfig(
            replications=args.replications,
            diversity_pairs=args.diversity_pairs,
            mm_prompts=args.mm_prompts,
            mm_repeats=args.mm_repeats,
            mm_pairs=args.mm_pairs,
            lengths=mode,
            seed=args.seed,
            guidance=guidance,
            steps=args.steps,
            diffusion_steps=diffusion_steps,
            diffusion_guidance=diffusion_guidance,
            subset=args.subset,
            foot_cleanup=args.foot_cleanup,
            contact_guidance=contact or 0,
            precision=args.precision,
        )
        results[mode] = evaluate_model(
            generate,
            evaluator,
            vectorizer,
            args.data,
            args.split,
            config,
            progress=lambda msg: print(msg, flush=True),
            only=only,
        )
    return {
        "model": None if model is None else str(model),
        "evaluator": evaluator_name,
        "results": results,
    }
