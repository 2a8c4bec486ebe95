"""The T2M evaluation protocol: replications of FID, R-precision, MM-Dist, Diversity, MModality.

What one replication does (T2M's final_evaluations.py, EricGuo5513/text-to-motion @ 72df96e):
1. The split is read with the standard loader (`Text2MotionDataset`: length filter, random crop
   to a multiple of 4 frames, one random caption per clip), seeded per replication, in a random
   order, in batches of 32; the last incomplete batch is dropped (T2M's drop_last).
2. Per batch: the evaluator embeds the captions (word vectors + POS one-hots -> bi-GRU), the
   real motions, and the generated motions for the same captions at the ground-truth lengths
   (or the length estimator's, `lengths="predicted"`). Every motion is normalised with the
   *evaluator's* statistics before embedding.
3. FID between the generated and the real embeddings of the split; R-precision top-1/2/3 and
   MM-Dist of (text, generated motion) in the same batches of 32; Diversity over 300 random
   pairs of generated motions; MultiModality over `mm_prompts` captions generated `mm_repeats`
   times each (10 pairs per prompt).
4. The Real row: a second pass over the real data with its own crops and captions, scored the
   same way against the first pass (so its FID is small but not 0, as in T2M).
The protocol's numbers (replications, batch, pairs, prompts, repeats, seed) are in every result.
Physical plausibility (foot skating, penetration, floating, jerk) of the generated joints is
reported beside it; it needs no evaluator.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
import torch

from dcmotion.evaluation.metrics import (
    diversity,
    fid_from_embeddings,
    multimodality,
    text_motion_matching,
)
from dcmotion.evaluation.protocol import format_mean_ci, mean_confidence_interval

__all__ = [
    "ProtocolConfig",
    "evaluate_model",
    "merge_results",
    "format_table",
    "embed_motions",
    "METRICS",
]

#: metric key -> (column title, better)
METRICS = {
    "r_precision_top1": ("R@1 ↑", "higher"),
    "r_precision_top2": ("R@2 ↑", "higher"),
    "r_precision_top3": ("R@3 ↑", "higher"),
    "fid": ("FID ↓", "lower"),
    "mm_dist": ("MM-Dist ↓", "lower"),
    "diversity": ("Diversity →", "real"),
    "multimodality": ("MModality ↑", "higher"),
}
PHYSICAL = ("skate_ratio", "penetration_m", "floating_m", "jerk")


#: Table VI's subsets (the paper names "long" and "complex" without defining them; ours):
#: entries of at least 6 seconds; entries with a caption of two or more verbs.
LONG_SECONDS = 6.0
SUBSETS = ("long", "complex")


def _complex(caption) -> bool:
    return sum(t.endswith("/VERB") for t in caption.tokens) >= 2


def subset_entries(entries: list, subset: str, fps: float) -> list:
    """The dataset entries of a Table VI subset: "long" keeps entries of at least
    LONG_SECONDS; "complex" keeps entries with a caption of two or more verbs, and only those
    captions (so the caption drawn for an item is a complex one)."""
    from dataclasses import replace

    if subset == "long":
        return [e for e in entries if e.length / fps >= LONG_SECONDS]
    if subset == "complex":
        out = []
        for e in entries:
            caps = [c for c in e.captions if _complex(c)]
            if caps:
                out.append(
                    replace(e, captions=tuple(caps) if isinstance(e.captions, tuple) else caps)
                )
        return out
    raise ValueError(f"unknown subset {subset!r}; expected one of {SUBSETS}")


@dataclass
class ProtocolConfig:
    """The protocol's numbers; T2M's defaults except where a CPU needs fewer (named in results)."""

    replications: int = 20
    batch_size: int = 32  # R-precision batch (T2M)
    diversity_pairs: int = 300  # T2M
    mm_prompts: int = 100  # T2M (mm_num_samples)
    mm_repeats: int = 30  # T2M (mm_num_repeats)
    mm_pairs: int = 10  # T2M (mm_num_times)
    lengths: Literal["gt", "predicted"] = "gt"
    seed: int = 0
    # generation settings
    guidance: float | None = None  # None: the model's default
    steps: int = 10
    diffusion_steps: int | None = None
    diffusion_guidance: float | None = None  # None: the model's default
    subset: str | None = None  # "long" | "complex": score only those entries (Table VI)
    foot_cleanup: bool = False  # the planted-feet root correction (dcmotion.motion.contact)
    contact_guidance: int = 0  # steps on each sampled residual (dcmotion.diffusion.guidance)
    precision: str = "float32"  # the networks' arithmetic (TextToMotion.__call__)

    def validate(self, num_clips: int) -> None:
        if self.replications < 1:
            raise ValueError(f"replications must be at least 1, got {self.replications}")
        usable = num_clips // self.batch_size * self.batch_size
        if usable < self.diversity_pairs:
            raise ValueError(
                f"the split gives {usable} motions in full batches of {self.batch_size}, fewer "
                f"than the {self.diversity_pairs} diversity pairs the protocol needs; lower "
                "--diversity-pairs or use a larger split"
            )
        if self.mm_prompts and self.mm_repeats < max(2, self.mm_pairs):
            raise ValueError(
                f"mm_repeats ({self.mm_repeats}) must be at least mm_pairs ({self.mm_pairs}) and 2"
            )


def embed_motions(evaluator, features: list[np.ndarray], device) -> torch.Tensor:
    """Embed de-normalised motions (each (T_i, F)) with the evaluator's own statistics -> (B, D)
    motion embeddings on the CPU (D: the evaluator's `dim_coemb_hidden`)."""
    lengths = [f.shape[0] for f in features]
    width = max(lengths)
    batch = np.zeros((len(features), width, features[0].shape[1]), dtype=np.float32)
    for i, f in enumerate(features):
        batch[i, : f.shape[0]] = f
    if not np.isfinite(batch).all():
        raise ValueError("a motion holds NaN or infinite values; refusing to score it")
    normed = evaluator.normalizer.normalize(torch.from_numpy(batch))
    mask = torch.arange(width)[None] < torch.tensor(lengths)[:, None]
    normed = normed * mask[..., None]
    with torch.no_grad():
        return evaluator.embed_motion(normed.to(device), torch.tensor(lengths)).cpu()


def _embed_texts(evaluator, vectorizer, tokens: list[list[str]], device) -> torch.Tensor:
    from dcmotion.evaluation.words import process_caption_batch

    cap = process_caption_batch(tokens, vectorizer)
    with torch.no_grad():
        return evaluator.embed_text(
            cap.word_embs.to(device), cap.pos_onehot.to(device), cap.lengths
        ).cpu()


def _physical(joints: list[np.ndarray], fps: float) -> dict[str, float]:
    from dcmotion.evaluation.physical import floating, foot_skating, ground_penetration, jerk

    per = {k: [] for k in PHYSICAL}
    for j in joints:
        per["skate_ratio"].append(foot_skating(j, fps=fps)["skate_ratio"])
        per["penetration_m"].append(ground_penetration(j))
        per["floating_m"].append(floating(j))
        per["jerk"].append(jerk(j, fps=fps))
    return {k: float(np.mean(v)) for k, v in per.items()}


def _pass(dataset, order, batch_size, fn):
    """Run fn(items) over full batches of `order`; returns the concatenated outputs."""
    outs = []
    for start in range(0, len(order) - batch_size + 1, batch_size):
        outs.append(fn([dataset[int(i)] for i in order[start : start + batch_size]]))
    return outs


def evaluate_model(
    generate: Callable | None,
    evaluator,
    vectorizer,
    data_dir,
    split: str,
    config: ProtocolConfig,
    *,
    progress: Callable[[str], None] | None = None,
    device: str = "cpu",
    only: Sequence[int] | None = None,
    source_conditioned: bool = False,
) -> dict:
    """Run the protocol (module docstring) and return a JSON-able result.

    Args:
        generate: (captions, lengths or None, seed) -> (features list of (T_i, F) de-normalised,
            joints list of (T_i, J, 3)); None scores the real data alone.
        evaluator: an `Evaluator` with its `normalizer`; vectorizer: its word vectors.
        data_dir, split: the dataset folder and split (raw features are read).
        only: run just these replication indices (of range(config.replications)). Every
            replication draws from its own seed, so parts run in separate processes and joined
            by `merge_results` give the result of one run (`dcmotion evaluate --workers`).
        source_conditioned: `generate` also receives the batch's real clips, a 4th argument
            (list of (T_i, F) de-normalised features, the crops the Real row scores), for rows
            made from the real motion (a tokenizer's reconstruction, its true tokens plus a
            sampled residual). Needs ground-truth lengths.
    """
    from dcmotion.data import HumanML3DFolder, Text2MotionDataset
    from dcmotion.motion.skeleton import get_skeleton

    folder = HumanML3DFolder(data_dir)
    if not folder.split_path(split).is_file():
        raise ValueError(f"{data_dir}: no split {split!r} ({folder.split_path(split)} is missing)")
    fps = float(get_skeleton(folder.skeleton).fps)
    data_norm = folder.normalizer()
    feature_dim = evaluator.config.dim_pose
    log = progress or (lambda msg: None)
    per_rep: dict[str, list] = {"Real": []}
    if generate is not None:
        per_rep["Model"] = []
    physical: dict[str, list] = {"Real": [], "Model": []}
    t_start = time.perf_counter()
    if source_conditioned and config.lengths != "gt":
        raise ValueError("rows made from the real clips need ground-truth lengths (lengths='gt')")
    if source_conditioned and config.mm_prompts:
        raise ValueError("rows made from the real clips have no MultiModality (mm_prompts=0)")
    reps = list(range(config.replications)) if only is None else sorted(set(only))
    if not reps or not all(0 <= r < config.replications for r in reps):
        raise ValueError(
            f"replications to run must be among 0..{config.replications - 1}, "
            f"got {list(only or [])}"
        )
    for rep in reps:
        seed = config.seed * 1000 + rep
        ds = Text2MotionDataset(folder, split, None, seed=seed)
        if config.subset is not None:
            ds.entries = subset_entries(ds.entries, config.subset, fps)
        ds.set_epoch(0)
        if rep == reps[0]:
            config.validate(len(ds))
            if ds[0].motion.shape[-1] != feature_dim:
                raise ValueError(
                    f"the evaluator takes {feature_dim}-d features, {data_dir} has "
                    f"{ds[0].motion.shape[-1]}-d ones"
                )
        order = np.random.default_rng(seed).permutation(len(ds))

        def score(items, make_motion):
            tokens = [it.tokens for it in items]
            text = _embed_texts(evaluator, vectorizer, tokens, device)
            feats, joints = make_motion(items)
            return text, embed_motions(evaluator, feats, device), joints

        def real_motion(items):
            from dcmotion.motion import features_to_joints

            # the loader normalises with the folder's statistics; the evaluator has its own
            feats = [data_norm.denormalize(it.motion[: it.length]).numpy() for it in items]
            return feats, [features_to_joints(f, folder.skeleton) for f in feats]

        batch_index = [0]

        def model_motion(items):
            captions = [it.caption for it in items]
            lengths = [it.length for it in items] if config.lengths == "gt" else None
            batch_index[0] += 1
            if source_conditioned:
                sources = [data_norm.denormalize(it.motion[: it.length]).numpy() for it in items]
                return generate(captions, lengths, seed * 10007 + batch_index[0], sources)
            return generate(captions, lengths, seed * 10007 + batch_index[0])

        real = _pass(ds, order, config.batch_size, lambda items: score(items, real_motion))
        real_text = torch.cat([r[0] for r in real])
        real_emb = torch.cat([r[1] for r in real])
        # the Real row: another pass with its own crops and captions
        ds2 = Text2MotionDataset(folder, split, None, seed=seed + 500_000)
        if config.subset is not None:
            ds2.entries = subset_entries(ds2.entries, config.subset, fps)
        ds2.set_epoch(0)
        again = _pass(ds2, order, config.batch_size, lambda items: score(items, real_motion))
        rows = {
            "Real": (
                torch.cat([a[0] for a in again]),
                torch.cat([a[1] for a in again]),
                [j for a in again for j in a[2]],
            )
        }
        if generate is not None:
            gen = _pass(ds, order, config.batch_size, lambda items: score(items, model_motion))
            rows["Model"] = (
                real_text,
                torch.cat([g[1] for g in gen]),
                [j for g in gen for j in g[2]],
            )
        for name, (text, motion, joints) in rows.items():
            match = text_motion_matching(text.numpy(), motion.numpy(), config.batch_size)
            r = {
                "fid": fid_from_embeddings(motion.numpy(), real_emb.numpy()),
                "mm_dist": match["mm_dist"],
                "diversity": diversity(motion.numpy(), config.diversity_pairs, seed=seed),
            }
            for k in range(3):
                r[f"r_precision_top{k + 1}"] = float(match["r_precision"][k])
            per_rep[name].append(r)
            physical[name].append(_physical(joints, fps))
        if generate is not None and config.mm_prompts:
            rng = np.random.default_rng(seed + 7)
            picks = rng.choice(len(ds), size=min(config.mm_prompts, len(ds)), replace=False)
            mm = []
            for p in picks:
                it = ds[int(p)]
                lengths = [it.length] * config.mm_repeats if config.lengths == "gt" else None
                feats, _ = generate([it.caption] * config.mm_repeats, lengths, seed * 7919 + int(p))
                mm.append(embed_motions(evaluator, feats, device).numpy())
            per_rep["Model"][-1]["multimodality"] = multimodality(
                np.stack(mm), config.mm_pairs, seed=seed
            )
        log(
            f"replication {rep + 1}/{config.replications}: "
            + ", ".join(
                f"{name} FID {v[-1]['fid']:.3f} R@3 {v[-1]['r_precision_top3']:.3f}"
                for name, v in per_rep.items()
            )
            + f" ({time.perf_counter() - t_start:.0f} s)"
        )

    if generate is None:
        physical.pop("Model")
    return {
        "protocol": {
            **asdict(config),
            "split": split,
            "data": str(data_dir),
            "name": "T2M final_evaluations (dcmotion.evaluation.t2m)",
        },
        "summary": _summarize(per_rep, physical),
        "replications": per_rep,
        "physical_replications": physical,
        "replication_indices": reps,
        "seconds": time.perf_counter() - t_start,
    }


def _summarize(per_rep: dict[str, list[dict]], physical: dict[str, list[dict]]) -> dict:
    """{row: {metric: {"mean", "ci95"}}} over the replications (METRICS, then PHYSICAL)."""
    summary = {}
    for name, reps in per_rep.items():
        summary[name] = {}
        for key in METRICS:
            values = [r[key] for r in reps if key in r]
            if values:
                mean, ci = mean_confidence_interval(np.asarray(values))
                summary[name][key] = {"mean": float(mean), "ci95": float(ci)}
        for key in PHYSICAL:
            values = np.asarray([p[key] for p in physical[name]])
            mean, ci = mean_confidence_interval(values)
            summary[name][key] = {"mean": float(mean), "ci95": float(ci)}
    return summary


def merge_results(parts: list[dict], seconds: float | None = None) -> dict:
    """Join `evaluate_model` results over disjoint replications of one protocol (in replication
    order) into the result one run over all of them gives. `seconds`: the wall clock of the
    whole (default: the slowest part's). Raises ValueError when the parts do not fit together."""
    if not parts:
        raise ValueError("no evaluation parts to merge")
    protocol = parts[0]["protocol"]
    if any(p["protocol"] != protocol for p in parts):
        raise ValueError("evaluation parts ran under different protocols")
    entries = sorted(
        ((r, p, i) for p in parts for i, r in enumerate(p["replication_indices"])),
        key=lambda e: e[0],
    )
    indices = [r for r, _, _ in entries]
    if indices != list(range(protocol["replications"])):
        raise ValueError(
            f"evaluation parts cover replications {indices}, expected each of "
            f"0..{protocol['replications'] - 1} once"
        )
    rows = list(parts[0]["replications"])
    per_rep = {n: [p["replications"][n][i] for _, p, i in entries] for n in rows}
    physical = {n: [p["physical_replications"][n][i] for _, p, i in entries] for n in rows}
    return {
        "protocol": protocol,
        "summary": _summarize(per_rep, physical),
        "replications": per_rep,
        "physical_replications": physical,
        "replication_indices": indices,
        "seconds": max(p["seconds"] for p in parts) if seconds is None else seconds,
    }


def format_table(results: dict[str, dict], title: str | None = None, physical: bool = False) -> str:
    """A Markdown table in the layout of the paper's Table I: one row per entry of `results`
    (row name -> a `summary` row), mean ± 95% CI."""
    keys = list(PHYSICAL) if physical else list(METRICS)
    titles = keys if physical else [METRICS[k][0] for k in keys]
    from dcmotion.io.markdown import markdown_table

    lines = [] if title is None else [f"**{title}**", ""]
    rows = []
    for name, row in results.items():
        cells = []
        for k in keys:
            v = row.get(k)
            cells.append("-" if v is None else format_mean_ci(v["mean"], v["ci95"], 3))
        rows.append([name, *cells])
    lines += markdown_table(["Method", *titles], rows)
    return "\n".join(lines) + "\n"
