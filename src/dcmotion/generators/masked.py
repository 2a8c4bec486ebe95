"""The structural token generator G_phi: a text-conditioned bidirectional masked transformer.

Section III-C of the paper, Fig. 3 and Algorithm 1 (stage 1). The input is the N structural
tokens y (B, N) of the tokenizer, some replaced by [MASK] (id K); the output is a distribution
over the K codes at every position. Text and target length enter as two prefix tokens
(`transformer.py`), optionally also through cross-attention to per-word features.

Training (`loss`), MoMask's recipe (models/mask_transformer/transformer.py) for the paper's
"mask with ratio rho, cross-entropy on the masked positions":
1. per sample u ~ U(0, 1), masked fraction gamma(u) of the config's schedule; the number masked
   is max(1, round(N gamma(u))), the positions the first ones of a random permutation;
2. BERT-style corruption of the masked inputs: 10% a random code, 88% of the rest [MASK], the
   remaining ~10.8% keep the true token (the model cannot trust any visible token blindly);
3. condition dropout: the text is replaced by the null condition with probability
   `cond_drop_prob`, which trains the unconditional model guidance needs;
4. cross-entropy averaged over the masked positions only.
Using the inference schedule for the training ratios makes the ratios seen in training the ones
that inference visits (u uniform <-> the step times t / S).

Inference (`generate`): start with every free position masked; at step t = 0..S-1 predict all
masked positions (guided logits, top-k, temperature, Gumbel-max sampling), then keep the most
confident new tokens so that exactly round(L gamma((t + 1) / S)) stay masked (`schedule.py`).
Confidence is the probability of the drawn token under the guided distribution before
temperature and top-k. A kept token is never re-masked (MoMask gives kept tokens a score of 1e5;
here they simply leave the masked set), so after S steps nothing is masked. A step that would
fix no token (e.g. step 0 for N = 16, S = 10, "cos2") is skipped without a network call.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dcmotion.generators.length import check_lengths
from dcmotion.generators.sampling import sample_logits
from dcmotion.generators.schedule import Schedule, masked_counts, masking_ratio
from dcmotion.generators.transformer import (
    ConditionalTransformer,
    GeneratorConfig,
    StepCondition,
    WordMemory,
    check_condition,
    check_tokens,
    check_training_batch,
    drop_condition,
    guided_logits,
    init_weights,
    prepare_condition,
)
from dcmotion.seeding import Generators, rand

__all__ = ["MaskedGeneratorConfig", "MaskedStructuralGenerator", "FREE"]

#: Marks a free (to be generated) position in `fixed_tokens` and a masked one in histories.
FREE = -1


@dataclass
class MaskedGeneratorConfig(GeneratorConfig):
    """GeneratorConfig plus the masking recipe."""

    schedule: Schedule = "cos2"  # training mask ratios, and generate's default
    random_token_prob: float = 0.1  # of masked inputs replaced by a random code (MoMask)
    mask_token_prob: float = 0.88  # of the other masked inputs set to [MASK] (MoMask)

    def validate(self) -> None:
        super().validate()
        for name in ("random_token_prob", "mask_token_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        masking_ratio(0.0, self.schedule)  # rejects an unknown schedule


class MaskedStructuralGenerator(nn.Module):
    """G_phi. Shapes: tokens (B, N) ids in [0, K); cond (B, C); lengths (B,) frames."""

    def __init__(self, config: MaskedGeneratorConfig) -> None:
        super().__init__()
        config.validate()
        self.config = config
        self.mask_id = config.num_codes  # [MASK] = K, one row past the codes
        self.token_embedding = nn.Embedding(config.num_codes + 1, config.d_model)
        self.transformer = ConditionalTransformer(config)
        self.head = nn.Linear(config.d_model, config.num_codes)  # codes only, never [MASK]
        init_weights(self.token_embedding)
        init_weights(self.head)

    # -- the network ------------------------------------------------------------------------
    def _logits(
        self,
        inputs: Tensor,
        cond: Tensor,
        units: Tensor,
        words: Tensor | None = None,
        word_mask: Tensor | None = None,
        memory: WordMemory | None = None,
    ) -> Tensor:
        hidden = self.transformer(
            self.token_embedding(inputs),
            cond,
            units,
            words=words,
            word_mask=word_mask,
            memory=memory,
        )
        return self.head(hidden[:, 2:])  # drop the text and length prefix

    def _guided_logits(self, inputs: Tensor, step: StepCondition) -> Tensor:
        """Logits (B, n, K) of inputs (B, n) under the loop's condition (`prepare_condition`)."""
        return guided_logits(self._logits, inputs, step)

    def logits(
        self,
        inputs: Tensor,
        cond: Tensor,
        lengths: Tensor | Sequence[int],
        *,
        words: Tensor | None = None,
        word_mask: Tensor | None = None,
        guidance: float = 1.0,
    ) -> Tensor:
        """inputs (B, N) ids in [0, K] (K = [MASK]) -> logits (B, N, K).

        guidance s != 1 returns uncond + s (cond - uncond), the unconditional pass using the
        null condition (cond = 0, no words) with the same length; s = 1 runs the conditional
        model alone.
        """
        c = self.config
        check_tokens(inputs, c, "inputs", allow=(self.mask_id,))
        cond, words, word_mask = check_condition(cond, words, word_mask, c)
        units = check_lengths(
            lengths, c.min_length_units, c.max_length_units, c.unit_length, batch=cond.shape[0]
        ).to(cond.device)
        step = prepare_condition(self.transformer, cond, units, words, word_mask, guidance)
        return self._guided_logits(inputs, step)

    # -- training ----------------------------------------------------------------------------
    def mask_tokens(
        self, tokens: Tensor, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor]:
        """Training corruption (module docstring, steps 1-2).

        tokens (B, N) -> (inputs (B, N) ids in [0, K], masked (B, N) bool: the positions the
        loss is computed on, whatever their input became).
        """
        c = self.config
        batch, n = tokens.shape
        device = tokens.device

        def rand(*shape: int) -> Tensor:
            return torch.rand(shape, generator=generator, device=device)

        ratio = masking_ratio(rand(batch), c.schedule)
        count = torch.round(ratio * n).clamp(min=1).long()  # (B,)
        rank = rand(batch, n).argsort(dim=1).argsort(dim=1)  # a random permutation per sample
        masked = rank < count[:, None]
        random_ids = torch.randint(0, c.num_codes, (batch, n), generator=generator, device=device)
        to_random = masked & (rand(batch, n) < c.random_token_prob)
        to_mask = masked & ~to_random & (rand(batch, n) < c.mask_token_prob)
        inputs = torch.where(to_random, random_ids, tokens)
        inputs = inputs.masked_fill(to_mask, self.mask_id)
        return inputs, masked

    def loss(
        self,
        tokens: Tensor,
        cond: Tensor,
        lengths: Tensor | Sequence[int],
        *,
        words: Tensor | None = None,
        word_mask: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, dict[str, float]]:
        """Masked-token cross-entropy of true tokens (B, N) given text and lengths (B,) frames.

        Returns (loss, metrics): `ce` (the loss) and `acc`, the argmax accuracy on the masked
        positions. `generator` makes the masking and dropout reproducible (validation).
        """
        c = self.config
        cond, words, word_mask, units = check_training_batch(
            tokens, cond, lengths, words, word_mask, c
        )
        inputs, masked = self.mask_tokens(tokens, generator)
        cond, word_mask, _ = drop_condition(
            cond, word_mask, c.cond_drop_prob if self.training else 0.0, generator
        )
        logits = self._logits(inputs, cond, units, words, word_mask)
        target = tokens[masked]
        loss = F.cross_entropy(logits[masked], target)
        accuracy = (logits.detach()[masked].argmax(-1) == target).float().mean()
        return loss, {"ce": float(loss.detach()), "acc": float(accuracy)}

    # -- inference ---------------------------------------------------------------------------
    @torch.no_grad()
    def generate(
        self,
        cond: Tensor,
        lengths: Tensor | Sequence[int],
        *,
        words: Tensor | None = None,
        word_mask: Tensor | None = None,
        steps: int = 10,
        guidance: float = 4.0,
        temperature: float = 1.0,
        topk: int | None = None,
        schedule: Schedule | None = None,
        generator: Generators = None,
        fixed_tokens: Tensor | None = None,
        return_history: bool = False,
    ) -> Tensor | tuple[Tensor, Tensor]:
        """Structural tokens for text (B, C) and lengths (B,) frames by S masked steps.

        Args:
            steps: S (MoMask evaluates with 10).
            guidance: classifier-free guidance scale s (MoMask: 4; 1 = conditional only).
            temperature: of the sampling (0 = argmax).
            topk: keep this many logits per position (None: all; MoMask keeps ceil(0.1 K)).
            schedule: "cos2" (paper) or "cos" (MoMask); None = the training schedule.
            generator: all randomness comes from it, so a seeded one gives the same tokens; one
                per sample (`dcmotion.seeding`) makes each sample's tokens independent of the
                batch (every step then draws each sample's noise, even a step the batch
                skips, so a sample's stream advances as it would alone).
            fixed_tokens: (B, N) ids to keep, FREE (-1) at positions to generate (editing);
                the schedule then runs over each sample's free positions.
            return_history: also return the tokens after every step.

        Returns tokens (B, N) int64 in [0, K), and with `return_history` also (B, S, N): the
        tokens after each step with FREE at positions still masked.
        Runs in eval mode (no dropout) and restores the previous mode.
        """
        c = self.config
        cond, words, word_mask = check_condition(cond, words, word_mask, c)
        units = check_lengths(
            lengths, c.min_length_units, c.max_length_units, c.unit_length, batch=cond.shape[0]
        ).to(cond.device)
        schedule = c.schedule if schedule is None else schedule
        if steps < 1:
            raise ValueError(f"steps must be at least 1, got {steps}")
        batch, n, device = cond.shape[0], c.num_tokens, cond.device

        tokens = torch.full((batch, n), self.mask_id, dtype=torch.long, device=device)
        if fixed_tokens is not None:
            check_tokens(fixed_tokens, c, "fixed_tokens", allow=(FREE,))
            if fixed_tokens.shape[0] != batch:
                raise ValueError(f"fixed_tokens has batch {fixed_tokens.shape[0]}, cond {batch}")
            fixed_tokens = fixed_tokens.to(device)
            tokens = torch.where(fixed_tokens == FREE, tokens, fixed_tokens)
        masked = tokens == self.mask_id  # (B, N) positions still to fill
        # (B, S): how many stay masked after each step, per sample (its own free count)
        free = masked.sum(dim=1).tolist()
        cache = {f: masked_counts(f, steps, schedule) for f in set(free)}
        remaining = torch.tensor([cache[f] for f in free], dtype=torch.long, device=device)

        per_sample = generator is not None and not isinstance(generator, torch.Generator)
        was_training = self.training
        self.eval()
        history = []
        try:
            step = prepare_condition(self.transformer, cond, units, words, word_mask, guidance)
            for t in range(steps):
                target = remaining[:, t]
                if not bool((masked.sum(dim=1) > target).any()):
                    if per_sample and temperature != 0:  # advance each stream as alone
                        rand((batch, n, c.num_codes), generator, device=device)
                else:
                    logits = self._guided_logits(tokens, step)
                    ids, confidence = sample_logits(logits, temperature, topk, generator)
                    # known tokens rank above every new one, so only new ones can be re-masked
                    confidence = confidence.masked_fill(~masked, float("inf"))
                    rank = confidence.argsort(dim=1, stable=True).argsort(dim=1)
                    still_masked = rank < target[:, None]  # the least confident new tokens
                    tokens = torch.where(masked & ~still_masked, ids, tokens)
                    masked = still_masked
                if return_history:
                    history.append(tokens.masked_fill(masked, FREE))
        finally:
            self.train(was_training)
        if return_history:
            return tokens, torch.stack(history, dim=1)
        return tokens
