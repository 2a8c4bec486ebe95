"""`TextToMotion`: text -> length -> structural tokens -> prototype -> residual -> motion.

Algorithm 1 of the paper, as one object that strings the trained stages together and owns
nothing else (no file I/O, no training):

    texts --text encoder--> c (B, C)
    lengths given, or drawn from the length estimator p(length | c)          [length]
    y^ = masked generator (S steps, guidance, temperature, top-k)            [tokens]
    z_q^ = C[y^]                                                             (prototype)
    r^ = DDIM(eps_psi(r_t, t, c, z_q^), 50 steps), un-scaled by target_std   [residual]
    z^ = z_q^ + r^ / s;  x^ = D(z^, length)  (normalised features)           [decode]
    features = denormalise(x^);  joints = features_to_joints(features)

The same class runs the paper's variants, whichever stages the checkpoints hold: no diffusion
(VQ-only: z^ = z_q^), full-latent diffusion (z^ drawn directly, no tokens), raw-motion diffusion
(the features drawn directly), or the autoregressive generator instead of the masked one.

Determinism: every sample draws its length, tokens and diffusion noise from its own
torch.Generator on the CPU, seeded from (seed, text, sample index) by sha256
(`dcmotion.seeding`), so a motion depends on its text, length, settings, seed and sample index
only, never on the other texts of the batch: a batch gives the motions of one-at-a-time calls
(the same tokens; features equal up to the float32 rounding of batched matrix products, which
oneDNN can order differently for another batch size). The sample index defaults to how often
the same text came earlier in the batch, so a repeated prompt gives different samples.

Loading (`from_pretrained`): a *pipeline folder* (a `pipeline.json` naming one checkpoint folder
per stage, with their hashes: what `dcmotion bundle` writes and the package ships), or a training
run of the diffusion stage (its checkpoint records the tokenizer, generator and length-estimator
runs it belongs to), or a generator run (tokens only, no residual). Finding and writing those
folders is `dcmotion.pipelines.folders`' job.
"""

from __future__ import annotations

import dataclasses
import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from dcmotion.diffusion.guidance import MAX_STEPS, ContactGuidance, guide_residual
from dcmotion.generators.transformer import GUIDANCE_MAX
from dcmotion.motion.skeleton import get_skeleton
from dcmotion.pipelines.folders import PIPELINE_FILE, PipelineError, inside_folder, resolve_stages
from dcmotion.seeding import check_seed, occurrence_indices, randn, sample_generators
from dcmotion.tokenizer.model import RESIDUAL_KINDS

__all__ = ["TextToMotion", "MotionBatch", "PipelineError"]

#: Arithmetic the networks can run in (`TextToMotion.__call__`).
PRECISIONS = ("float32", "bfloat16", "int8")
#: Bounds of the sampling settings `generate` accepts: far beyond any useful value (guidance
#: 1-10 and temperature 0-2 are the useful ranges), tight enough that a typo such as 1e30 is an
#: error instead of a motion whose every token is the same.
TEMPERATURE_MAX = 100.0
STEPS_MAX = 1000


@dataclass
class MotionBatch:
    """What `TextToMotion` returns for B texts.

    features: per sample (T_i, F) float32, de-normalised HumanML3D features.
    joints: per sample (T_i, J, 3) float32 joint positions in the skeleton's unit
        (metres for t2m), y up, recovered from the features (`features_to_joints`, "ric").
    lengths: frames per sample (T_i). tokens: (B, N) structural tokens, None without a generator.
    timings: seconds per stage ("text", "length", "tokens", "residual", "contact",
        "decode", "joints"; "contact" only with contact guidance).
    """

    texts: list[str]
    lengths: list[int]
    features: list[np.ndarray]
    joints: list[np.ndarray]
    tokens: np.ndarray | None
    timings: dict[str, float]
    settings: dict[str, Any] = field(default_factory=dict)
    skeleton: str = "t2m"
    fps: float = 20.0

    def __len__(self) -> int:
        return len(self.texts)


class _Timer:
    """Seconds per named stage: `with timer("tokens"): ...` adds the span to times["tokens"]."""

    def __init__(self) -> None:
        self.times: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - start


class TextToMotion:
    """The DC-Motion pipeline (module docstring). Build with `from_pretrained` or from models.

    Args:
        tokenizer: a trained `Tokenizer` (its normaliser and residual scale come with it).
        text_encoder: the text encoder the other stages were trained with.
        generator: masked or autoregressive token generator (None: no structural tokens, only
            valid with a diffusion of target "latent" or "motion").
        diffusion: a `ResidualDenoiser` (None: decode the prototype alone, VQ-only).
        length_estimator: used when no lengths are given (None: lengths are required).
    """

    def __init__(
        self,
        tokenizer,
        text_encoder,
        generator=None,
        diffusion=None,
        length_estimator=None,
        device: str | torch.device = "cpu",
    ) -> None:
        self.tokenizer = tokenizer.eval()
        self.text_encoder = text_encoder
        self.generator = None if generator is None else generator.eval()
        self.diffusion = None if diffusion is None else diffusion.eval()
        self.length_estimator = None if length_estimator is None else length_estimator.eval()
        if self.diffusion is not None:
            target = self.diffusion.config.target
            if target == "residual" and self.tokenizer.kind not in RESIDUAL_KINDS:
                raise PipelineError(
                    f"residual diffusion needs a tokenizer of kind "
                    f"{' or '.join(RESIDUAL_KINDS)}, got "
                    f"{self.tokenizer.kind!r}"
                )
            if self.diffusion.config.uses_structure and self.generator is None:
                raise PipelineError(
                    f"the diffusion model is conditioned on structure "
                    f"(condition {self.diffusion.config.condition!r}) but no "
                    "generator was given"
                )
        elif self.generator is None:
            raise PipelineError("a pipeline needs a token generator, a diffusion model, or both")
        self.device = torch.device(device)
        for module in (self.tokenizer, self.generator, self.diffusion, self.length_estimator):
            if module is not None:
                module.to(self.device)
        self._int8: TextToMotion | None = None  # `int8_pipeline`, built on first use

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, path: str | Path, device: str | torch.device = "cpu") -> TextToMotion:
        """Load from a pipeline folder, a diffusion run or a generator run (module docstring).
        Raises PipelineError / CheckpointError naming the path when something is missing,
        damaged or from mismatched stages."""
        paths = resolve_stages(path)
        root = Path(path) if (Path(path) / PIPELINE_FILE).is_file() else None
        return cls.from_checkpoints(**paths, device=device, root=root)

    @classmethod
    def from_checkpoints(
        cls,
        tokenizer,
        generator=None,
        diffusion=None,
        length=None,
        device: str | torch.device = "cpu",
        root: str | Path | None = None,
    ) -> TextToMotion:
        """Load each stage from its checkpoint (or run) folder; parents are checked (a stage
        trained with another tokenizer or text encoder is refused). `root`: the pipeline
        folder the stages come from; a text-encoder path they record must lie inside it."""
        from dcmotion.diffusion.stage import load_diffusion
        from dcmotion.generators.stage import load_generator
        from dcmotion.text import load_text_encoder
        from dcmotion.tokenizer.stage import load_tokenizer
        from dcmotion.training.checkpoint import load_checkpoint

        tok = load_tokenizer(tokenizer)
        first = generator if generator is not None else diffusion
        if first is None:
            raise PipelineError(f"{tokenizer}: a pipeline needs a generator or a diffusion model")
        text_cfg = load_checkpoint(first, weights=False).config.get("text", {})
        text_path = text_cfg.get("path")
        if root is not None and text_path is not None:
            # inside the pipeline folder, or a hub id of the Hugging Face cache ("org/name",
            # which names no folder here); never an absolute path or one leading out of it
            inside = inside_folder(Path(root), str(text_path), f"{first}: text encoder")
            text_path = inside if inside.exists() else str(text_path)
        encoder = load_text_encoder(text_cfg.get("encoder", "minilm"), text_path)
        gen = None
        if generator is not None:
            gen = load_generator(generator, tokenizer=tok, text_encoder=encoder)
            if gen.checkpoint.stage not in ("generator", "ar"):
                raise PipelineError(
                    f"{generator}: a {gen.checkpoint.stage!r} checkpoint, expected "
                    "a token generator ('generator' or 'ar')"
                )
        diff = None
        if diffusion is not None:
            diff = load_diffusion(diffusion, tokenizer=tok, text_encoder=encoder)
        est = None
        if length is not None:
            est = load_generator(length, text_encoder=encoder)
            if est.checkpoint.stage != "length":
                raise PipelineError(
                    f"{length}: a {est.checkpoint.stage!r} checkpoint, expected a length estimator"
                )
        return cls(tok, encoder, gen, diff, est, device=device)

    def save_pretrained(self, path: str | Path, *, half: bool = False, force: bool = False) -> Path:
        """Write this pipeline as a pipeline folder that `from_pretrained(path)` loads: the
        loaded modules' current weights (float16 with `half`), each with the config and
        provenance of the checkpoint it was loaded from, and `pipeline.json` with the hashes.
        Written beside `path` and renamed into place; an existing `path` needs `force`.
        PipelineError for a module that was not loaded from a checkpoint (its training
        config is unknown: train it with `dcmotion train`, or use `bundle_pipeline`)."""
        from dcmotion.pipelines.folders import write_pipeline_folder

        stages = {}
        for name, module in self._stages().items():
            ckpt = getattr(module, "checkpoint", None)
            if ckpt is None:
                raise PipelineError(
                    f"save_pretrained: the {name} was not loaded from a checkpoint, "
                    "so its training config is unknown"
                )
            stages[name] = (module.state_dict(), ckpt)
        return write_pipeline_folder(path, stages, half=half, force=force)

    def _stages(self) -> dict[str, torch.nn.Module]:
        """Stage name (as in a pipeline folder) -> loaded module, for the stages present."""
        modules = {
            "tokenizer": self.tokenizer,
            "generator": self.generator,
            "diffusion": self.diffusion,
            "length": self.length_estimator,
        }
        return {name: module for name, module in modules.items() if module is not None}

    def hashes(self) -> dict[str, str]:
        """sha256 of every loaded stage's weights (for the records `generate` writes)."""
        out = {}
        for name, module in self._stages().items():
            ckpt = getattr(module, "checkpoint", None)
            if ckpt is not None:
                out[name] = ckpt.sha256
        return out

    @property
    def skeleton(self) -> str:
        return self.tokenizer.normalizer.skeleton

    @property
    def fps(self) -> float:
        """Frames per second of the pipeline's skeleton (20 for t2m)."""
        return float(get_skeleton(self.skeleton).fps)

    @property
    def frame_unit(self) -> int:
        """Lengths are multiples of this many frames (4: the T2M crops the generators saw)."""
        configs = [m.config for m in (self.generator, self.diffusion) if m is not None]
        return max((c.unit_length for c in configs), default=1)

    @property
    def default_guidance(self) -> float | None:
        """The token guidance `generate` uses when none is given: the generator's
        `GeneratorConfig.sampling_guidance` (a bundle may set its own); None without a generator."""
        return None if self.generator is None else float(self.generator.config.sampling_guidance)

    def round_frames(self, frames: float) -> int:
        """A duration in frames rounded to a multiple of `frame_unit`; the range is not checked
        (see `length_range`)."""
        unit = self.frame_unit
        return int(round(float(frames) / unit)) * unit

    @property
    def length_range(self) -> tuple[int, int]:
        """(min, max) frames every stage accepts (the decoder's max_len included)."""
        configs = [m.config for m in (self.generator, self.diffusion) if m is not None]
        lo = max(c.min_length_units * c.unit_length for c in configs)
        hi = min(c.max_length_units * c.unit_length for c in configs)
        hi = min(hi, self.tokenizer.config.max_len)
        if self.diffusion is not None and self.diffusion.config.target == "motion":
            hi = min(hi, self.diffusion.config.max_frames)
        return lo, hi

    # -- generation -----------------------------------------------------------------------------
    def __call__(
        self,
        texts: str | list[str],
        lengths: int | list[int] | None = None,
        *,
        precision: Literal["float32", "bfloat16", "int8"] = "float32",
        **settings,
    ) -> MotionBatch:
        """Generate one motion per text (`generate` has the arguments and settings).

        precision: "float32"; "bfloat16" to run the generator and the denoiser under
            `torch.autocast` in bfloat16 (the decoder stays float32), faster on CPUs with
            bfloat16 units; or "int8" (CPU) to run the text encoder and the token generator
            with int8 weights (`int8_pipeline`). The samples of both differ from float32 ones
            (docs/performance.md has the speed and the protocol's metrics).
        """
        if precision not in PRECISIONS:
            raise PipelineError(f"precision {precision!r}: expected one of {list(PRECISIONS)}")
        if precision == "bfloat16" and settings.get("compiled"):
            raise PipelineError("compiled token steps run in float32 or int8, not bfloat16")
        pipe = self.int8_pipeline() if precision == "int8" else self
        with torch.autocast(
            self.device.type, dtype=torch.bfloat16, enabled=precision == "bfloat16"
        ):
            out = pipe.generate(texts, lengths, **settings)
        out.settings["precision"] = precision
        return out

    def int8_pipeline(self) -> TextToMotion:
        """This pipeline with the text encoder and the token generator converted to int8
        weights (`dcmotion.int8.int8_copy`: one scale per output row, products with bfloat16
        activations), built once and kept. The length estimator, the denoiser and the decoder
        are this pipeline's own, in float32 (the denoiser's one or few steps gain nothing
        measurable; the decoder's rounding would show in the joints). PipelineError off the
        CPU or where torch has no int8-weight kernel."""
        if self._int8 is None:
            from dcmotion.int8 import int8_available, int8_copy

            if self.device.type != "cpu":
                raise PipelineError(f"precision 'int8' runs on the CPU, not on {self.device}")
            if not int8_available():
                raise PipelineError(
                    f"precision 'int8' needs torch._weight_int8pack_mm, which torch "
                    f"{torch.__version__} does not have"
                )
            generator = None if self.generator is None else int8_copy(self.generator)
            self._int8 = TextToMotion(
                self.tokenizer,
                self.text_encoder.int8_copy(),
                generator,
                self.diffusion,
                self.length_estimator,
                device=self.device,
            )
        return self._int8

    def _check_compilable(self) -> None:
        """PipelineError unless this pipeline's token generator can run compiled steps (a
        left-to-right one without cross-attention), before any work is done. A pipeline
        without a token generator has no steps to compile and is left alone."""
        from dcmotion.generators.autoregressive import AutoregressiveGenerator

        if self.generator is None:
            return
        if not isinstance(self.generator, AutoregressiveGenerator):
            raise PipelineError(
                "compiled steps are for a left-to-right token generator; this model's is masked"
            )
        if self.generator.config.cross_attention:
            raise PipelineError(
                "compiled steps support left-to-right generators without cross-attention"
            )

    @property
    def has_residual(self) -> bool:
        """Whether the diffusion samples a residual to the tokens (contact guidance refines it)."""
        return self.diffusion is not None and self.diffusion.config.target == "residual"

    def resolve_contact_guidance(self, guidance=None):
        """The contact guidance to run, `ContactGuidance` (dcmotion.diffusion.guidance): from
        a number of steps with the default weights, from a `ContactGuidance` as given, or the
        model's default (`noise.sampling_contact_steps`) when None. PipelineError for a bad
        value, or for steps > 0 on a model with no sampled residual."""
        if guidance is None:
            steps = self.diffusion.config.noise.sampling_contact_steps if self.has_residual else 0
            return ContactGuidance(steps=steps)
        if isinstance(guidance, ContactGuidance):
            try:
                guidance.validate()
            except ValueError as error:
                raise PipelineError(str(error)) from None
        elif isinstance(guidance, bool) or not isinstance(guidance, int | np.integer):
            raise PipelineError(
                f"contact guidance {guidance!r}: expected an integer in [0, {MAX_STEPS}]"
            )
        elif not 0 <= guidance <= MAX_STEPS:
            raise PipelineError(
                f"contact guidance {guidance}: expected an integer in [0, {MAX_STEPS}]"
            )
        else:
            guidance = ContactGuidance(steps=int(guidance))
        if guidance.steps and not self.has_residual:
            raise PipelineError(
                f"contact guidance {guidance.steps}: it refines a sampled residual, and this "
                "model has "
                + (
                    "no diffusion"
                    if self.diffusion is None
                    else f"none (its diffusion samples the {self.diffusion.config.target})"
                )
            )
        return guidance

    @torch.no_grad()
    def generate(
        self,
        texts: str | list[str],
        lengths: int | list[int] | None = None,
        *,
        seed: int = 0,
        guidance: float | None = None,
        steps: int = 10,
        temperature: float = 1.0,
        topk: int | None = None,
        diffusion_steps: int | None = None,
        diffusion_guidance: float | None = None,
        length_mode: Literal["sample", "argmax"] = "sample",
        foot_cleanup: bool = False,
        contact_guidance: int | ContactGuidance | None = None,
        samples: int | list[int] | None = None,
        compiled: bool = False,
    ) -> MotionBatch:
        """Generate one motion per text.

        Args:
            texts: a prompt or a list of B prompts (non-empty; long ones are truncated with a
                warning by the text encoder).
            lengths: frames per prompt (one int for all, or B ints), inside `length_range`;
                None draws them from the length estimator (`length_mode`).
            seed: an integer in [0, 2**64 - 1]; all randomness (lengths, tokens, diffusion
                noise) comes from it, sample by sample (module docstring).
            samples: the sample index of each text (one int for all, or B ints; None: how
                often the same text came earlier in `texts`). Sample k of a text is the same
                motion whichever batch it is drawn in.
            guidance, steps, temperature, topk: the token generator's classifier-free guidance
                (None: the model's default, `GeneratorConfig.sampling_guidance`: 4 unless the
                bundle sets its own; 3 bundled), masked steps S, sampling temperature and
                top-k.
            diffusion_steps: DDIM steps (None: the model's default, 50 in the paper).
            diffusion_guidance: classifier-free guidance of the denoiser on the text (None:
                the model's default, `noise.sampling_guidance`; 1 bundled, 2.5 trained).
            contact_guidance: gradient steps that refine the sampled residual so that the feet
                the decoded motion marks as planted hold, keeping the root's path
                (`dcmotion.diffusion.guidance`; None: the model's default,
                `noise.sampling_contact_steps`, 0 unless the bundle sets its own; 0: off), or
                a `ContactGuidance` with its own weights. Only a residual diffusion has a
                residual to refine.
            foot_cleanup: move the root so that feet the motion marks as planted do not slide
                (`dcmotion.motion.contact.remove_foot_sliding`; the pose is unchanged, the
                distance travelled can shrink: docs/diffusion.md, "Sliding feet").
            compiled: run the left-to-right generator's token steps as one graph each,
                compiled by `torch.compile` (5-12 s the first time per batch size, less once
                inductor has cached it on disk; kept for the process; inductor needs a C++
                compiler), for many calls of one or a few
                sentences (`AutoregressiveGenerator.generate`; docs/performance.md). A rare
                token can differ from the uncompiled steps' (rounding); each compiled result
                is deterministic and the same batched as alone.
        """
        from dcmotion.diffusion.schedule import ddim_sample
        from dcmotion.motion import features_to_joints

        if isinstance(texts, str):
            texts = [texts]
        texts = list(texts)
        if not texts:
            raise PipelineError("no texts given")
        batch = len(texts)
        seed = check_seed(seed)
        if guidance is None:
            guidance = self.default_guidance
        _check_sampling(guidance, steps, temperature, topk, diffusion_steps, diffusion_guidance)
        if compiled:
            self._check_compilable()
        if samples is None:
            samples = occurrence_indices(texts)
        elif isinstance(samples, int | np.integer):
            samples = [int(samples)] * batch
        if len(samples) != batch:
            raise PipelineError(f"samples has {len(samples)} entries for {batch} texts")
        samples = [int(k) for k in samples]
        timer = _Timer()
        rng = sample_generators(seed, texts, samples)  # one stream per sample
        dev = self.device

        with timer("text"):
            text = self.text_encoder.encode(texts)
            cond = text.pooled.to(dev)
            # per-word features for a generator with cross-attention
            words = {}
            if self.generator is not None and getattr(
                self.generator.config, "cross_attention", False
            ):
                words = {"words": text.tokens.to(dev), "word_mask": text.mask.to(dev)}
        lo, hi = self.length_range
        with timer("length"):
            if lengths is None:
                if self.length_estimator is None:
                    raise PipelineError("no lengths given and the pipeline has no length estimator")
                frames = self.length_estimator.predict(cond, mode=length_mode, generator=rng)
                frames = frames.clamp(lo, hi).cpu()
            else:
                if isinstance(lengths, int | np.integer):
                    lengths = [int(lengths)] * batch
                frames = torch.as_tensor(list(lengths))
                if frames.dim() != 1 or len(frames) != batch:
                    raise PipelineError(f"lengths has {len(frames)} entries for {batch} texts")
                if frames.is_floating_point():
                    raise PipelineError(f"lengths must be integer frames, got {lengths!r}")
                bad = (frames < lo) | (frames > hi)
                if bad.any():
                    raise PipelineError(
                        f"length {int(frames[bad][0])} frames is outside the "
                        f"model's range [{lo}, {hi}] frames"
                    )
        frames_dev = frames.to(dev)

        if self.diffusion is not None and diffusion_guidance is None:  # the model's default
            diffusion_guidance = self.diffusion.config.noise.sampling_guidance
        contact = self.resolve_contact_guidance(contact_guidance)
        tokens = prototype = None
        # a diffusion of z or x without structure needs no tokens (full-latent / raw-motion)
        needs_tokens = (
            self.diffusion is None
            or self.diffusion.config.uses_structure
            or (self.diffusion.config.target == "residual")
        )
        if self.generator is not None and needs_tokens:
            with timer("tokens"):
                from dcmotion.generators.masked import MaskedStructuralGenerator

                kwargs = dict(
                    guidance=guidance, temperature=temperature, topk=topk, generator=rng, **words
                )
                if isinstance(self.generator, MaskedStructuralGenerator):  # AR has no steps
                    kwargs["steps"] = steps
                elif compiled:  # `_check_compilable` has passed
                    kwargs["compiled"] = True
                try:
                    tokens = self.generator.generate(cond, frames_dev, **kwargs)
                except RuntimeError as error:
                    if not compiled:
                        raise
                    raise PipelineError(str(error)) from error
                prototype = self.tokenizer.prototype(tokens)

        latent, residual = prototype, None
        features_norm = None
        if self.diffusion is not None:
            with timer("residual"):
                d = self.diffusion
                c = d.config
                units = frames_dev // c.unit_length
                t_max = int(frames.max())
                frame_mask = None
                if c.target == "motion":
                    frame_mask = torch.arange(t_max, device=dev)[None] < frames_dev[:, None]
                    shape = (batch, t_max, c.in_dim)
                else:
                    shape = (batch, c.num_tokens, c.in_dim)
                structure = prototype if c.uses_structure else None
                start_noise = None
                if c.target == "motion":  # each sample's noise at its own length, zero padded
                    start_noise = torch.zeros(shape)
                    for i, n in enumerate(frames.tolist()):
                        start_noise[i, :n] = randn((n, c.in_dim), rng[i])

                def eps_fn(x_t, t):
                    return d.guided_eps(
                        x_t, t, cond, structure, units, frame_mask, diffusion_guidance
                    )

                sample = (
                    ddim_sample(
                        eps_fn,
                        shape,
                        c.noise,
                        steps=diffusion_steps,
                        generator=rng,
                        device=dev,
                        noise=start_noise,
                    )
                    * d.target_std
                )
                if c.target == "residual":
                    residual = sample
                elif c.target == "latent":
                    latent = sample
                else:
                    features_norm = sample.masked_fill(~frame_mask[..., None], 0.0)

        # the decoder and what follows run in float32 (a few ms): under bfloat16 autocast their
        # rounding shows as frame-to-frame noise in the joints (docs/performance.md)
        with torch.autocast(self.device.type, enabled=False):
            if residual is not None and contact.steps:
                with timer("contact"):  # the decoder in float32, as below
                    residual = guide_residual(
                        self.tokenizer, tokens, frames_dev, residual.float(), contact
                    )
            with timer("decode"):
                if residual is not None:  # z^ = z_q^ + r^ / s (the tokenizer's own composition)
                    features_norm = self.tokenizer.decode_tokens(
                        tokens, frames_dev, residual.float()
                    )
                elif features_norm is None:
                    features_norm = self.tokenizer.decode(latent.float(), frames_dev)
                feats = self.tokenizer.normalizer.denormalize(features_norm.float().cpu())
            if foot_cleanup:
                from dcmotion.motion.contact import remove_foot_sliding

                with timer("feet"):
                    feats = [
                        remove_foot_sliding(feats[i, :n], self.skeleton)
                        for i, n in enumerate(frames.tolist())
                    ]
            with timer("joints"):
                out_feats, out_joints = [], []
                for i, n in enumerate(frames.tolist()):
                    f = feats[i][:n]
                    out_feats.append(f.numpy().astype(np.float32))
                    out_joints.append(
                        features_to_joints(f, self.skeleton).numpy().astype(np.float32)
                    )
        settings = dict(
            seed=seed,
            samples=samples,
            guidance=guidance,
            steps=steps,
            temperature=temperature,
            topk=topk,
            diffusion_steps=diffusion_steps
            or (self.diffusion.config.noise.sampling_steps if self.diffusion else None),
            diffusion_guidance=diffusion_guidance if self.diffusion else None,
            length_mode=length_mode if lengths is None else "given",
            foot_cleanup=bool(foot_cleanup),
            contact_guidance=contact.steps
            if contact == ContactGuidance(steps=contact.steps)
            else dataclasses.asdict(contact),
            compiled=bool(compiled),
        )
        return MotionBatch(
            texts=texts,
            lengths=frames.tolist(),
            features=out_feats,
            joints=out_joints,
            tokens=None if tokens is None else tokens.cpu().numpy(),
            timings=timer.times,
            settings=settings,
            skeleton=self.skeleton,
            fps=self.fps,
        )


def _check_sampling(
    guidance, steps, temperature, topk, diffusion_steps, diffusion_guidance
) -> None:
    """PipelineError naming the first sampling setting that is not a usable number: NaN or an
    infinite guidance / temperature would give every token the same id without complaint."""

    def number(name, value, lo, hi=GUIDANCE_MAX):
        if isinstance(value, bool) or not isinstance(value, int | float | np.number):
            raise PipelineError(f"{name} {value!r}: expected a number in [{lo:g}, {hi:g}]")
        if not (math.isfinite(value) and lo <= value <= hi):
            raise PipelineError(f"{name} {value!r}: expected a finite number in [{lo:g}, {hi:g}]")

    def integer(name, value, lo, hi):
        if (
            isinstance(value, bool)
            or not isinstance(value, int | np.integer)
            or not (lo <= value <= hi)
        ):
            raise PipelineError(f"{name} {value!r}: expected an integer in [{lo}, {hi}]")

    if guidance is not None:
        number("guidance", guidance, 0.0)
    number("temperature", temperature, 0.0, TEMPERATURE_MAX)
    integer("steps", steps, 1, STEPS_MAX)
    if topk is not None:
        integer("topk", topk, 1, 2**31 - 1)
    if diffusion_steps is not None:
        integer("diffusion steps", diffusion_steps, 1, STEPS_MAX)
    if diffusion_guidance is not None:
        number("diffusion guidance", diffusion_guidance, 0.0)
