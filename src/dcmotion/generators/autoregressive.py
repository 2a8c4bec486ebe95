"""The left-to-right baseline of Table VI: a causal transformer over the structural tokens.

T2M-GPT's recipe (Mael-zys/T2M-GPT @ b1446f1: models/t2m_trans.py, train_t2m_trans.py) on our
tokens and conditioning: the sequence [text token, length token, y_1, ..., y_{N-1}] predicts y_1,
..., y_N, each output seeing only what is to its left. N is fixed for every motion, so there is no
end token and no padding: the target length is a condition (the same length token as the masked
generator), not something the model decides by stopping.

Training (`loss`): teacher forcing; each input token is kept with probability `pkeep` and
otherwise replaced by a random code (T2M-GPT's corruption, which makes the model robust to its
own mistakes at inference); condition dropout as in the masked generator; cross-entropy over
all N positions. Inference (`generate`): N steps, one token each, with guidance, top-k,
temperature and Gumbel-max sampling from a `torch.Generator`. Each step runs the new token
alone through the layers, attending to the earlier positions' keys and values kept in a cache
(`ConditionalTransformer.extend`), so the N steps cost about one pass over the sequence instead
of N passes over growing prefixes (benchmarks/bench_generators.py measures both).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dcmotion.generators.length import check_lengths
from dcmotion.generators.sampling import draw_ids, guide, gumbel_max, top_k_filter
from dcmotion.generators.transformer import (
    ConditionalTransformer,
    GeneratorConfig,
    KeyValueCache,
    StepCondition,
    WordMemory,
    check_condition,
    check_training_batch,
    drop_condition,
    guided_logits,
    init_weights,
    prepare_condition,
)
from dcmotion.seeding import Generators, rand

__all__ = ["AutoregressiveGeneratorConfig", "AutoregressiveGenerator"]


@dataclass
class AutoregressiveGeneratorConfig(GeneratorConfig):
    """GeneratorConfig plus T2M-GPT's input corruption."""

    pkeep: float = 0.5  # probability an input token is kept (T2M-GPT README); 1 disables

    def validate(self) -> None:
        super().validate()
        if not 0.0 <= self.pkeep <= 1.0:
            raise ValueError(f"pkeep must be in [0, 1], got {self.pkeep}")


class AutoregressiveGenerator(nn.Module):
    """Shapes: tokens (B, N) ids in [0, K); cond (B, C); lengths (B,) frames."""

    def __init__(self, config: AutoregressiveGeneratorConfig) -> None:
        super().__init__()
        config.validate()
        self.config = config
        self.token_embedding = nn.Embedding(config.num_codes, config.d_model)
        self.transformer = ConditionalTransformer(config)
        self.head = nn.Linear(config.d_model, config.num_codes)
        init_weights(self.token_embedding)
        init_weights(self.head)

    def _logits(
        self,
        prefix: Tensor,
        cond: Tensor,
        units: Tensor,
        words: Tensor | None = None,
        word_mask: Tensor | None = None,
        memory: WordMemory | None = None,
    ) -> Tensor:
        hidden = self.transformer(
            self.token_embedding(prefix),
            cond,
            units,
            causal=True,
            words=words,
            word_mask=word_mask,
            memory=memory,
        )
        # outputs at the length token and y_1..y_n predict y_1..y_{n+1}
        return self.head(hidden[:, 1:])

    def _guided_logits(self, prefix: Tensor, step: StepCondition) -> Tensor:
        """Logits (B, n, K) of prefix (B, n) under the loop's condition (`prepare_condition`)."""
        return guided_logits(self._logits, prefix, step)

    def _check_prefix(self, prefix: Tensor, batch: int) -> None:
        c = self.config
        if prefix.dim() != 2 or prefix.shape[0] != batch or prefix.shape[1] > c.num_tokens - 1:
            raise ValueError(
                f"prefix must be (B = {batch}, n) with n <= N - 1 = "
                f"{c.num_tokens - 1}, got {tuple(prefix.shape)}"
            )
        if prefix.is_floating_point() or prefix.dtype == torch.bool:
            raise ValueError(f"prefix must be integer ids, got dtype {prefix.dtype}")
        bad = (prefix < 0) | (prefix >= c.num_codes)
        if bad.any():
            raise ValueError(
                f"prefix holds id {int(prefix[bad][0])}, outside [0, K = {c.num_codes})"
            )

    def logits(
        self,
        prefix: Tensor,
        cond: Tensor,
        lengths: Tensor | Sequence[int],
        *,
        words: Tensor | None = None,
        word_mask: Tensor | None = None,
        guidance: float = 1.0,
    ) -> Tensor:
        """prefix (B, n) = y_1..y_n, 0 <= n <= N - 1 -> logits (B, n + 1, K) for y_1..y_{n+1}.

        Teacher forcing is `logits(tokens[:, :-1], ...)` (B, N, K); the next token during
        generation is the last row. guidance as in `MaskedStructuralGenerator.logits`.
        """
        c = self.config
        cond, words, word_mask = check_condition(cond, words, word_mask, c)
        self._check_prefix(prefix, cond.shape[0])
        units = check_lengths(
            lengths, c.min_length_units, c.max_length_units, c.unit_length, batch=cond.shape[0]
        ).to(cond.device)
        step = prepare_condition(self.transformer, cond, units, words, word_mask, guidance)
        return self._guided_logits(prefix, step)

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
        """Next-token cross-entropy of tokens (B, N) given text and lengths (B,) frames.

        Returns (loss, metrics): `ce` and `acc`, the teacher-forced argmax accuracy over all N
        positions (on the corrupted inputs the model was given).
        """
        c = self.config
        cond, words, word_mask, units = check_training_batch(
            tokens, cond, lengths, words, word_mask, c
        )
        prefix = tokens[:, :-1]
        if self.training and c.pkeep < 1.0:  # corruption is a training regulariser only
            keep = torch.rand(prefix.shape, generator=generator, device=prefix.device) < c.pkeep
            noise = torch.randint(
                0, c.num_codes, prefix.shape, generator=generator, device=prefix.device
            )
            prefix = torch.where(keep, prefix, noise)
        cond, word_mask, _ = drop_condition(
            cond, word_mask, c.cond_drop_prob if self.training else 0.0, generator
        )
        logits = self._logits(prefix, cond, units, words, word_mask)  # (B, N, K)
        loss = F.cross_entropy(logits.flatten(0, 1), tokens.flatten())
        accuracy = (logits.detach().argmax(-1) == tokens).float().mean()
        return loss, {"ce": float(loss.detach()), "acc": float(accuracy)}

    @torch.no_grad()
    def generate(
        self,
        cond: Tensor,
        lengths: Tensor | Sequence[int],
        *,
        words: Tensor | None = None,
        word_mask: Tensor | None = None,
        guidance: float = 1.0,
        temperature: float = 1.0,
        topk: int | None = None,
        generator: Generators = None,
        compiled: bool = False,
    ) -> Tensor:
        """Tokens (B, N) int64 for text (B, C) and lengths (B,) frames, left to right.

        Token i is drawn from the logits of the prefix y_1..y_{i-1} alone (the last row of
        `logits(y_1..y_{i-1})`, computed incrementally with a key/value cache); sampling settings
        as in `MaskedStructuralGenerator.generate` (T2M-GPT uses no guidance: the default 1);
        `generator` may be one per sample (`dcmotion.seeding`).
        Runs in eval mode (no dropout) and restores the previous mode.

        compiled: run each step and its draw as one graph compiled by `torch.compile`
            (inductor; it needs a C++ compiler on the CPU; `_fixed_draw`): fixed shapes, one
            compilation per batch size and sampling mode (`GRAPH_LIMIT`), kept for the life of
            the process. The logits match the uncompiled steps' to rounding, so a rare token
            can differ; models with cross-attention are not supported. RuntimeError where
            compiling fails.
        """
        c = self.config
        cond, words, word_mask = check_condition(cond, words, word_mask, c)
        units = check_lengths(
            lengths, c.min_length_units, c.max_length_units, c.unit_length, batch=cond.shape[0]
        ).to(cond.device)
        tokens = torch.empty(cond.shape[0], c.num_tokens, dtype=torch.long, device=cond.device)
        was_training = self.training
        self.eval()
        # inference mode skips the view and version tracking of ~100 small ops a step; the
        # tokens are written into a tensor made outside it, so callers may train on them
        try:
            with torch.inference_mode():
                step = prepare_condition(self.transformer, cond, units, words, word_mask, guidance)
                if compiled:
                    self._compiled_generate(step, temperature, topk, generator, tokens)
                    return tokens
                guided = step.guidance != 1.0
                cache = KeyValueCache(capacity=2 + c.num_tokens)
                rows = len(step.cond)  # 2B with guidance: [conditional, null]
                empty = self.token_embedding.weight.new_zeros(rows, 0, c.d_model)
                hidden = self.transformer.extend(
                    empty, cache, cond=step.cond, units=step.units, memory=step.memory
                )
                for i in range(c.num_tokens):
                    logits = self.head(hidden[:, -1])  # the last position predicts token i
                    if guided:
                        logits = guide(*logits.chunk(2), step.guidance)
                    ids = draw_ids(logits, temperature, topk, generator)
                    tokens[:, i] = ids
                    if i + 1 < c.num_tokens:
                        new = self.token_embedding(ids.repeat(2) if guided else ids)[:, None]
                        hidden = self.transformer.extend(new, cache, memory=step.memory)
        finally:
            self.train(was_training)
        return tokens

    def _fixed_draw(
        self,
        x: Tensor,
        position: Tensor,
        noise: Tensor,
        keys: list[Tensor],
        values: list[Tensor],
        scale: Tensor,
        temperature: Tensor,
        guided: bool,
        greedy: bool,
        topk: int | None,
    ) -> Tensor:
        """One fixed-shape step (`ConditionalTransformer.step_fixed`) and the draw of the next
        token, the graph `compiled=True` compiles: x (rows, 1, d) the input at `position`
        (1,) int64, noise (B, K) uniform draws for the Gumbel-max -> ids (B,) int64. The
        guidance scale and the temperature are 0-d tensors, so other values reuse the graph;
        `guided` (rows = 2B, [conditional, null]; else B), `greedy` (temperature 0: the argmax)
        and topk are fixed in it."""
        logits = self.head(self.transformer.step_fixed(x, position, keys, values)[:, -1])
        if guided:
            logits = guide(*logits.chunk(2), scale)
        logits = top_k_filter(logits, topk)
        if greedy:
            return logits.argmax(dim=-1)
        return gumbel_max(logits, temperature, noise)

    def _compiled_generate(
        self,
        step: StepCondition,
        temperature: float,
        topk: int | None,
        generator: Generators,
        tokens: Tensor,
    ) -> None:
        """`generate`'s loop by one compiled graph a step (`_fixed_draw`), writing tokens
        (B, N). The text and length tokens go in one position at a time (causal attention
        gives the rows of passing them together); the noise of all N draws is drawn first,
        step by step, so each generator gives what the uncompiled loop draws from it."""
        c, t = self.config, self.transformer
        if c.cross_attention:
            raise ValueError("compiled steps support generators without cross-attention")
        if torch.is_autocast_enabled("cpu"):
            raise ValueError("compiled steps run in float32 or with int8 weights, not autocast")
        batch, guided = len(tokens), step.guidance != 1.0
        rows, heads = len(step.cond), t.layers[0].self_attn.num_heads
        weight = self.token_embedding.weight
        capacity = 2 + c.num_tokens
        shape = (rows, heads, capacity, c.d_model // heads)
        keys = [weight.new_zeros(shape) for _ in t.layers]
        values = [weight.new_zeros(shape) for _ in t.layers]
        positions = torch.arange(capacity, device=weight.device)[:, None]
        draws = (batch, c.num_codes)
        if temperature == 0:
            noise = weight.new_zeros(c.num_tokens, *draws)
        else:  # the uncompiled loop's draws, in its order
            noise = [rand(draws, generator, device=weight.device) for _ in range(c.num_tokens)]
            noise = torch.stack(noise)
        global _compiled_draw
        if _compiled_draw is None:  # one compiled function; its graphs are kept per generator
            _compiled_draw = torch.compile(
                AutoregressiveGenerator._fixed_draw, fullgraph=True, dynamic=False
            )
        compiled = functools.partial(_compiled_draw, self)
        numbers = weight.new_tensor(step.guidance), weight.new_tensor(temperature or 1.0)
        settings = (*numbers, guided, temperature == 0, topk)
        # with the strides of every later input (a size-1 axis keeps its slice's stride under
        # .contiguous()): another stride would be another graph
        prefix = t._prefix(step.cond, step.units)
        first, second = (
            prefix[:, p : p + 1].clone(memory_format=torch.contiguous_format) for p in range(2)
        )
        # graphs are kept per code object, so every generator instance, batch size and
        # setting counts against one limit: GRAPH_LIMIT rather than torch's default 8
        limit = torch._dynamo.config.patch(recompile_limit=GRAPH_LIMIT)
        try:  # the text token's draw is not used; the length token's is y_1's
            with limit:  # a new graph is compiled here, if one is needed
                compiled(first, positions[0], noise[0], keys, values, *settings)
                ids = compiled(second, positions[1], noise[0], keys, values, *settings)
        except Exception as error:  # inductor's failures have many types (no compiler, ...)
            message = str(error).strip().splitlines()
            why = (
                f"the limit of {GRAPH_LIMIT} graphs of the step is reached (one per generator, "
                "batch size, guidance on or off, temperature 0 or not, top-k and thread count)"
                if "RecompileLimit" in type(error).__name__
                else "the usual cause: no working C++ compiler for inductor"
            )
            raise RuntimeError(
                f"compiling the token steps with torch.compile failed: {type(error).__name__}: "
                f"{message[0] if message else ''} ({why}; generate without compiled steps)"
            ) from error
        tokens[:, 0] = ids
        for i in range(1, c.num_tokens):
            x = self.token_embedding(ids.repeat(2) if guided else ids)[:, None] + t.position[i - 1]
            ids = compiled(x, positions[1 + i], noise[i], keys, values, *settings)
            tokens[:, i] = ids


#: How many graphs of the compiled step a process may build (torch._dynamo's recompile_limit
#: while one is compiled): generators x batch sizes x settings in use.
GRAPH_LIMIT = 64

#: `torch.compile` of `AutoregressiveGenerator._fixed_draw`, made on the first use of
#: `compiled=True` in the process.
_compiled_draw = None
