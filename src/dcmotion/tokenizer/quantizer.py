"""Codebook quantisers: `VectorQuantizer` (one codebook) and `ResidualVectorQuantizer` (RVQ).

DC-VAE uses vector quantisation as a decomposition, not as the final representation: a latent
token z_i gets its structural token y_i = argmin_k ||z_i - e_k||², its prototype z_q = e_y, and
the tokenizer keeps r = s (z - z_q) as a continuous latent. So `forward` returns the raw
prototype (no straight-through inside) beside a straight-through value, and the tokenizer picks
what its decoder sees: the plain VQ-VAE baseline decodes `straight_through`, DC-VAE decodes
z_q + r / s, and the RVQ baseline (MoMask) stacks levels, each quantising what the earlier levels
left over.

Codebook learning follows MoMask / T2M-GPT's QuantizeEMAReset by default (MoMask
models/vq/quantizer.py, T2M-GPT models/quantize_cnn.py):

* the codebook is initialised from the first training batch's encoder vectors (`init="data"`);
* each code is an exponential moving average (decay 0.99) of the vectors assigned to it: an EMA
  count n_k and an EMA sum m_k, with e_k = m_k / n~_k and n~_k the Laplace-smoothed count;
* a code whose EMA count falls below `dead_code_threshold` (1.0) is replaced, every training
  step, by a random encoder vector of the current batch.

`ema=False` gives the loss-based codebook of the paper's equation instead (a Parameter trained by
the codebook loss ||sg[z] - z_q||²), with the same init and dead-code rules.

Why this is written here rather than taken from vector-quantize-pytorch: the library's defaults
and rules differ from those the baselines were published with, and some change between releases
(lucidrains/vector-quantize-pytorch @ 0d7d1aa, vector_quantize_pytorch.py): EMA decay 0.8,
rotation-trick gradients on by default, a dead-code rule that in
1.34 became "below a ratio of the *mean* cluster size", k-means init that runs on the first eval
call, and quantize dropout that is always on instead of MoMask's 20%. The rules here are short
enough to own exactly, together with what tokenizer training needs from them under DDP: every
rank keeps a bit-identical codebook (EMA statistics are summed across ranks; random choices are
made on rank 0 and broadcast).

Modes: in `train()` a forward may change the codebook (init, EMA, reset); in `eval()` it never
does. `CodeUsage` accumulates a code histogram over many batches for validation reports.
Keep the quantiser's buffers in float32 (autocast is fine: distances are taken in float32).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "INITS",
    "CodeUsage",
    "QuantizerOutput",
    "ResidualQuantizerOutput",
    "ResidualVectorQuantizer",
    "VectorQuantizer",
    "perplexity",
    "squared_distances",
]

INITS = ("data", "random")

# MoMask / T2M-GPT `_tile`: when a batch has fewer vectors than codes are needed, the repeated
# copies get Gaussian noise of std 0.01 / sqrt(D) so that they become distinct codes.
_TILE_NOISE = 0.01


# --- pure functions ---------------------------------------------------------------------------


def squared_distances(z: Tensor, codebook: Tensor) -> Tensor:
    """||z_i - e_k||² between every vector and every code.

    Args:
        z: (..., D) vectors.
        codebook: (K, D) code vectors.

    Returns:
        (..., K) float32 squared Euclidean distances.
    """
    # The expanded form ||z||² - 2 z·e + ||e||² costs one matmul instead of a (..., K, D)
    # difference tensor. Autocast is off so the argmin is taken in float32 (in bfloat16 nearby
    # codes tie); the clamp removes the small negatives that cancellation leaves.
    with torch.autocast(device_type=z.device.type, enabled=False):
        flat = z.reshape(-1, z.shape[-1]).float()
        codes = codebook.float()
        d = flat.pow(2).sum(1, keepdim=True) - 2.0 * flat @ codes.T + codes.pow(2).sum(1)
    return d.clamp_min(0.0).reshape(*z.shape[:-1], codebook.shape[0])


def perplexity(counts: Tensor) -> Tensor:
    """exp(entropy) of a code histogram: the effective number of codes in use.

    Uniform use of k codes gives k, a single code gives 1, an empty histogram gives 0.

    Args:
        counts: (K,) non-negative counts.

    Returns:
        0-d float32 tensor.
    """
    counts = counts.detach().float()
    total = counts.sum()
    p = counts / total.clamp_min(1e-12)
    entropy = -(p * p.clamp_min(1e-12).log()).sum()  # 0 log 0 = 0
    return torch.where(total > 0, entropy.exp(), torch.zeros_like(entropy))


# --- distributed helpers: no-ops unless torch.distributed runs with more than one rank ----------


def _distributed() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def _all_reduce_sum(t: Tensor) -> None:
    if _distributed():
        dist.all_reduce(t, op=dist.ReduceOp.SUM)


def _broadcast_int(value: int, device: torch.device) -> int:
    """Rank 0's `value` on every rank (the value itself when not distributed)."""
    if not _distributed():
        return value
    t = torch.tensor([value], dtype=torch.int64, device=device)
    dist.broadcast(t, src=0)
    return int(t.item())


def _sample_rows(candidates: Tensor, count: int) -> Tensor:
    """`count` rows of `candidates` (M, D), M >= 1, in random order.

    Without replacement while M allows; beyond that the rows are tiled and every repeat gets
    noise of std 0.01 / sqrt(D) (MoMask / T2M-GPT `_tile`), the first copy staying on the data.
    """
    m, d = candidates.shape
    shuffled = candidates[torch.randperm(m, device=candidates.device)]
    if m >= count:
        return shuffled[:count].clone()
    tiled = shuffled.repeat(math.ceil(count / m), 1)[:count]
    noise = torch.randn_like(tiled) * (_TILE_NOISE / math.sqrt(d))
    noise[:m] = 0.0
    return tiled + noise


def _rows_from_rank0(candidates: Tensor, count: int) -> Tensor | None:
    """`count` rows drawn from rank 0's `candidates` (M, D), identical on every rank.

    None when rank 0 has no candidate (then no rank changes anything). Drawing on one rank and
    broadcasting is what keeps data init and dead-code reset identical across DDP ranks.
    """
    available = _broadcast_int(len(candidates), candidates.device)
    if available == 0:
        return None
    if not _distributed():
        return _sample_rows(candidates, count)
    if dist.get_rank() == 0:
        rows = _sample_rows(candidates, count)
    else:
        rows = candidates.new_empty(count, candidates.shape[1])
    dist.broadcast(rows, src=0)
    return rows


# --- argument checks --------------------------------------------------------------------------


def _check_int(name: str, value: object, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")


def _check_number(name: str, value: object, ok: bool, expected: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not ok:
        raise ValueError(f"{name} must be {expected}, got {value!r}")


# --- one codebook -----------------------------------------------------------------------------


@dataclass
class QuantizerOutput:
    """One `VectorQuantizer` forward, for z of shape (B, N, D).

    Attributes:
        prototype: (B, N, D) the code vectors e_y, zeros at masked positions. Carries gradient to
            the codebook when `ema=False`, never to z.
        straight_through: (B, N, D) the value of `prototype` with the gradient of z
            (z + sg[e_y - z]); zeros, with zero gradient, at masked positions.
        indices: (B, N) int64 structural tokens y, -1 at masked positions.
        commitment_loss: () ||z - sg[e_y]||², mean over valid positions and channels.
        codebook_loss: () ||sg[z] - e_y||², same mean; 0 when `ema=True` (EMA learns the codes).
        loss: () commitment_weight * commitment_loss + codebook_weight * codebook_loss.
        perplexity: () exp(entropy) of this batch's code histogram (this rank's batch).
        usage: () fraction of the K codes used at least once in this batch.
    """

    prototype: Tensor
    straight_through: Tensor
    indices: Tensor
    commitment_loss: Tensor
    codebook_loss: Tensor
    loss: Tensor
    perplexity: Tensor
    usage: Tensor


class VectorQuantizer(nn.Module):
    """A codebook of K vectors of size D with nearest-code assignment.

    Args:
        num_codes: K, at least 2.
        dim: D, the latent channel size.
        decay: EMA decay of the cluster counts and sums, in (0, 1). 0.99 as MoMask and T2M-GPT.
            With `ema=False` it still sets the EMA count that the dead-code rule reads.
        ema: learn the codebook by EMA (a buffer, no gradient), else by the codebook loss (a
            Parameter, for an optimiser).
        dead_code_threshold: a code whose EMA count (summed over ranks) falls below this is
            replaced by a random valid vector of the batch, every training step; 0 turns resets
            off. 1.0 as MoMask and T2M-GPT, which assumes batches with many more tokens than
            codes: with B * N (times the number of ranks) near K, healthy codes dip below 1.
        init: "data" initialises the codebook from the first training batch (once; recorded in
            the `initialized` buffer, so it survives save/load); "random" draws N(0, 1), which
            suits a latent with unit-scale channels.
        commitment_weight: weight of the commitment loss in `loss` (MoMask uses 0.02).
        codebook_weight: weight of the codebook loss in `loss` (matters only with `ema=False`).
        eps: Laplace smoothing of the EMA counts, so a code that lost its vectors does not divide
            by zero.

    State (all in `state_dict`): `vectors` (K, D) the codebook; `cluster_size` (K,) EMA counts;
    `vector_sum` (K, D) EMA sums (only with `ema=True`); `initialized` () bool.
    """

    def __init__(
        self,
        num_codes: int,
        dim: int,
        *,
        decay: float = 0.99,
        ema: bool = True,
        dead_code_threshold: float = 1.0,
        init: str = "data",
        commitment_weight: float = 1.0,
        codebook_weight: float = 1.0,
        eps: float = 1e-5,
    ) -> None:
        super().__init__()
        _check_int("num_codes", num_codes, 2)
        _check_int("dim", dim, 1)
        _check_number("decay", decay, 0.0 < decay < 1.0, "a number in the open interval (0, 1)")
        _check_number(
            "dead_code_threshold",
            dead_code_threshold,
            dead_code_threshold >= 0,
            "a number >= 0 (0 disables dead-code reset)",
        )
        for name, weight in (
            ("commitment_weight", commitment_weight),
            ("codebook_weight", codebook_weight),
        ):
            _check_number(name, weight, weight >= 0, "a number >= 0")
        _check_number("eps", eps, eps > 0, "a number > 0")
        if init not in INITS:
            raise ValueError(f"init must be one of {INITS}, got {init!r}")
        self.num_codes, self.dim = num_codes, dim
        self.decay, self.ema, self.init = float(decay), bool(ema), init
        self.dead_code_threshold, self.eps = float(dead_code_threshold), float(eps)
        self.commitment_weight = float(commitment_weight)
        self.codebook_weight = float(codebook_weight)

        # Zeros until the data init makes "not initialised" visible rather than plausible.
        vectors = torch.randn(num_codes, dim) if init == "random" else torch.zeros(num_codes, dim)
        if self.ema:
            self.register_buffer("vectors", vectors)
            self.register_buffer("vector_sum", vectors.clone())
        else:
            self.vectors = nn.Parameter(vectors)
        # Every code starts with a pseudo-count of one vector at its initial value, as in
        # QuantizeEMAReset.init_codebook; the EMA forgets it at rate (1 - decay).
        self.register_buffer("cluster_size", torch.ones(num_codes))
        self.register_buffer("initialized", torch.tensor(init == "random"))

    def extra_repr(self) -> str:
        return (
            f"num_codes={self.num_codes}, dim={self.dim}, ema={self.ema}, decay={self.decay}, "
            f"dead_code_threshold={self.dead_code_threshold}, init={self.init!r}"
        )

    @property
    def codebook(self) -> Tensor:
        """(K, D) the code vectors e_k (the Parameter itself when `ema=False`)."""
        return self.vectors

    def distances(self, z: Tensor) -> Tensor:
        """(..., D) -> (..., K) float32 squared distances to every code."""
        return squared_distances(z, self.vectors)

    def lookup(self, indices: Tensor) -> Tensor:
        """Code vectors for structural tokens: (B, N) int64 -> (B, N, D); index -1 gives zeros.

        Any leading shape works. Carries gradient to the codebook when `ema=False`.
        """
        valid = indices >= 0
        vectors = F.embedding(indices.clamp_min(0), self.vectors)
        return torch.where(valid[..., None], vectors, 0.0)

    def forward(self, z: Tensor, mask: Tensor | None = None) -> QuantizerOutput:
        """Assign every valid token its nearest code; in training, learn the codebook.

        Args:
            z: (B, N, D) latent tokens.
            mask: (B, N) bool, True at valid positions; None means all valid. Masked positions
                get index -1 and zero vectors, and take no part in losses, EMA or resets.

        Returns:
            `QuantizerOutput`; the prototype uses the codebook as it was before this step's
            update (the update changes it afterwards in training mode).
        """
        valid = self._valid(z, mask)
        keep = valid[..., None]
        if mask is not None:
            # Zero the padding first: it may hold anything, and a NaN there would reach the
            # gradient of z through the squared losses even behind a torch.where.
            z = torch.where(keep, z, 0.0)
        initialized = bool(self.initialized)
        if self.training and not initialized:
            with torch.no_grad():
                self._init_from_data(z.detach()[valid])
        elif not self.training and not initialized:
            warnings.warn(
                "VectorQuantizer(init='data') used in eval mode before any training "
                "forward: the codebook is still all zeros",
                stacklevel=2,
            )

        with torch.no_grad():
            indices = self.distances(z).argmin(-1).masked_fill(~valid, -1)
        prototype = self.lookup(indices).to(z.dtype)
        straight_through = z + (prototype - z).detach()  # zero at padding, as z and e_y are

        # Means over valid elements only: padding, zero in both z and e_y, adds 0 to the sums.
        n = (valid.sum() * self.dim).clamp_min(1)
        commitment = (z - prototype.detach()).pow(2).sum() / n
        if self.ema:
            codebook = torch.zeros((), device=z.device, dtype=commitment.dtype)
        else:
            codebook = (z.detach() - prototype).pow(2).sum() / n
        loss = self.commitment_weight * commitment + self.codebook_weight * codebook

        flat = indices.clamp_min(0).reshape(-1)
        weights = valid.reshape(-1).to(self.cluster_size.dtype)
        counts = torch.zeros_like(self.cluster_size).index_add_(0, flat, weights)
        if self.training:
            with torch.no_grad():
                self._learn(z.detach(), valid, flat, counts)
        return QuantizerOutput(
            prototype=prototype,
            straight_through=straight_through,
            indices=indices,
            commitment_loss=commitment,
            codebook_loss=codebook,
            loss=loss,
            perplexity=perplexity(counts),
            usage=(counts > 0).float().mean(),
        )

    # --- training-time updates (no grad) ---

    def _valid(self, z: Tensor, mask: Tensor | None) -> Tensor:
        if z.ndim != 3 or z.shape[-1] != self.dim:
            raise ValueError(f"expected z of shape (B, N, {self.dim}), got {tuple(z.shape)}")
        if mask is None:
            return torch.ones(z.shape[:2], dtype=torch.bool, device=z.device)
        if mask.dtype != torch.bool or mask.shape != z.shape[:2]:
            raise ValueError(
                f"expected a bool mask of shape {tuple(z.shape[:2])}, "
                f"got {mask.dtype} {tuple(mask.shape)}"
            )
        return mask

    def _init_from_data(self, candidates: Tensor) -> None:
        """Codebook <- K vectors of rank 0's batch (M, D); a no-op while the batch is empty."""
        rows = _rows_from_rank0(candidates.to(self.vectors.dtype), self.num_codes)
        if rows is None:
            return
        self.vectors.copy_(rows)
        if self.ema:
            self.vector_sum.copy_(rows)
        self.cluster_size.fill_(1.0)
        self.initialized.fill_(True)

    def _learn(self, z: Tensor, valid: Tensor, flat: Tensor, counts: Tensor) -> None:
        """EMA update of counts (and sums, codes), then dead-code reset.

        Args:
            z: (B, N, D) detached latents, zero at padding; valid: (B, N) bool; flat: (B * N,)
            code per position (0 at padding, whose weight in `counts` is 0); counts: (K,) this
            rank's histogram.
        """
        dtype = self.cluster_size.dtype
        # Counts and sums travel in one buffer: one all-reduce per step instead of two.
        stats = torch.zeros(self.num_codes, self.dim + 1, dtype=dtype, device=z.device)
        stats[:, -1] = counts
        if self.ema:
            stats[:, :-1].index_add_(0, flat, z.reshape(-1, self.dim).to(dtype))
        _all_reduce_sum(stats)
        self.cluster_size.mul_(self.decay).add_(stats[:, -1], alpha=1.0 - self.decay)
        if self.ema:
            self.vector_sum.mul_(self.decay).add_(stats[:, :-1], alpha=1.0 - self.decay)
            # Laplace smoothing keeps the total count and lifts empty clusters off zero.
            total = self.cluster_size.sum()
            smoothed = (self.cluster_size + self.eps) / (total + self.num_codes * self.eps) * total
            self.vectors.copy_(self.vector_sum / smoothed[:, None])
        if self.dead_code_threshold > 0:
            self._reset_dead_codes(z, valid)

    def _reset_dead_codes(self, z: Tensor, valid: Tensor) -> None:
        """Replace codes with EMA count < threshold by random valid vectors of rank 0's batch.

        The EMA state of a revived code is set as if it had just seen `threshold` copies of its
        new vector, so e = sum / count holds; a revived code that attracts nothing falls below
        the threshold again after one step and is redrawn (MoMask's every-step rule).
        """
        dead = self.cluster_size < self.dead_code_threshold  # identical on every rank
        n_dead = int(dead.sum())
        if n_dead == 0:
            return
        rows = _rows_from_rank0(z[valid].to(self.vectors.dtype), n_dead)
        if rows is None:
            return
        self.vectors[dead] = rows
        self.cluster_size[dead] = self.dead_code_threshold
        if self.ema:
            self.vector_sum[dead] = rows * self.dead_code_threshold


# --- stacked residual levels (the RVQ baseline) -----------------------------------------------


@dataclass
class ResidualQuantizerOutput:
    """One `ResidualVectorQuantizer` forward, for z of shape (B, N, D) and Q levels.

    Attributes:
        prototype: (B, N, D) sum of the active levels' code vectors, zeros at masked positions.
        straight_through: (B, N, D) z + sg[prototype - z] (gradient reaches z once, unscaled).
        indices: (B, N, Q) int64, -1 at masked positions and at dropped levels.
        level_commitment_loss, level_codebook_loss, level_loss: (Q,) per level, 0 when dropped.
        commitment_loss, codebook_loss, loss: () means over the active levels (as MoMask).
        perplexity, usage: (Q,) per level for this batch, 0 when dropped.
        num_active_levels: how many leading levels ran (Q unless quantize dropout struck).
    """

    prototype: Tensor
    straight_through: Tensor
    indices: Tensor
    level_commitment_loss: Tensor
    level_codebook_loss: Tensor
    level_loss: Tensor
    commitment_loss: Tensor
    codebook_loss: Tensor
    loss: Tensor
    perplexity: Tensor
    usage: Tensor
    num_active_levels: int


class ResidualVectorQuantizer(nn.Module):
    """Q stacked codebooks: level q quantises z minus the (stop-gradient) prototypes of levels < q.

    Args:
        num_levels: Q, at least 1 (MoMask uses 6).
        num_codes, dim: K and D of every level.
        quantize_dropout_prob: probability per training forward of keeping only levels 0..k,
            k uniform in [0, Q - 1] (MoMask's 0.2; k = Q - 1 keeps all). Under DDP, rank 0 draws
            k, so every rank runs the same levels and their EMA collectives stay matched.
        shared_codebook: one codebook for all levels (MoMask's released model does not share).
        **vq_kwargs: passed to every `VectorQuantizer` (decay, ema, dead_code_threshold, ...).
    """

    def __init__(
        self,
        num_levels: int,
        num_codes: int,
        dim: int,
        *,
        quantize_dropout_prob: float = 0.2,
        shared_codebook: bool = False,
        **vq_kwargs: object,
    ) -> None:
        super().__init__()
        _check_int("num_levels", num_levels, 1)
        p = quantize_dropout_prob
        _check_number("quantize_dropout_prob", p, 0.0 <= p <= 1.0, "a probability in [0, 1]")
        self.num_levels, self.num_codes, self.dim = num_levels, num_codes, dim
        self.quantize_dropout_prob, self.shared_codebook = float(p), bool(shared_codebook)
        n = 1 if shared_codebook else num_levels
        self.quantizers = nn.ModuleList(
            VectorQuantizer(num_codes, dim, **vq_kwargs) for _ in range(n)
        )

    def level(self, q: int) -> VectorQuantizer:
        """The quantiser of level q (the same one for every level with a shared codebook)."""
        return self.quantizers[0 if self.shared_codebook else q]

    @property
    def codebooks(self) -> Tensor:
        """(Q, K, D) every level's code vectors."""
        return torch.stack([self.level(q).codebook for q in range(self.num_levels)])

    def lookup(self, indices: Tensor, levels: int | None = None) -> Tensor:
        """Sum of code vectors: (B, N, Q) int64 -> (B, N, D); -1 contributes zero.

        Args:
            indices: (B, N, Q) per-level structural tokens.
            levels: decode from the first `levels` levels only (1..Q); None means all.
        """
        if indices.shape[-1] != self.num_levels:
            raise ValueError(
                f"expected indices of shape (B, N, {self.num_levels}), got {tuple(indices.shape)}"
            )
        levels = self.num_levels if levels is None else levels
        ok = not isinstance(levels, bool) and isinstance(levels, int)
        if not ok or not 1 <= levels <= self.num_levels:
            raise ValueError(f"levels must be an integer in [1, {self.num_levels}], got {levels!r}")
        out = self.level(0).lookup(indices[..., 0])
        for q in range(1, levels):
            out = out + self.level(q).lookup(indices[..., q])
        return out

    def _active_levels(self, device: torch.device) -> int:
        active = self.num_levels
        if self.training and self.quantize_dropout_prob > 0:
            if torch.rand(()).item() < self.quantize_dropout_prob:
                active = int(torch.randint(0, self.num_levels, ()).item()) + 1
        return _broadcast_int(active, device)

    def forward(self, z: Tensor, mask: Tensor | None = None) -> ResidualQuantizerOutput:
        """Quantise z level by level.

        Args:
            z: (B, N, D) latent tokens.
            mask: (B, N) bool, True at valid positions, or None.
        """
        valid = self.level(0)._valid(z, mask)
        if mask is not None:
            z = torch.where(valid[..., None], z, 0.0)  # padding may hold anything
        active = self._active_levels(z.device)
        q_total = self.num_levels
        indices = torch.full((*z.shape[:2], q_total), -1, dtype=torch.int64, device=z.device)
        zero = z.new_zeros(())
        commit, codebook, loss = [zero] * q_total, [zero] * q_total, [zero] * q_total
        ppl, usage = [zero.float()] * q_total, [zero.float()] * q_total
        residual, prototype = z, torch.zeros_like(z)
        for q in range(active):
            out = self.level(q)(residual, mask)
            # MoMask: the next level sees what this one left, through the stop-gradient of this
            # prototype, so its commitment loss still pulls on z.
            residual = residual - out.prototype.detach()
            prototype = prototype + out.prototype
            indices[..., q] = out.indices
            commit[q], codebook[q], loss[q] = out.commitment_loss, out.codebook_loss, out.loss
            ppl[q], usage[q] = out.perplexity, out.usage
        # One straight-through on the sum. (MoMask sums each level's straight-through output,
        # which multiplies the decoder's gradient into z by the number of active levels.)
        straight_through = z + (prototype - z).detach()
        commit_t, codebook_t, loss_t = torch.stack(commit), torch.stack(codebook), torch.stack(loss)
        return ResidualQuantizerOutput(
            prototype=prototype,
            straight_through=straight_through,
            indices=indices,
            level_commitment_loss=commit_t,
            level_codebook_loss=codebook_t,
            level_loss=loss_t,
            commitment_loss=commit_t.sum() / active,
            codebook_loss=codebook_t.sum() / active,
            loss=loss_t.sum() / active,
            perplexity=torch.stack(ppl),
            usage=torch.stack(usage),
            num_active_levels=active,
        )


# --- long-running usage statistics ------------------------------------------------------------


class CodeUsage:
    """A code histogram accumulated over many batches (validation, dataset statistics).

    Usage:

        usage = CodeUsage(num_codes=2048)
        for batch in loader:
            usage.update(quantizer(z, mask).indices)   # -1 entries are ignored
        usage.all_reduce()                             # under DDP, before reading
        usage.usage, usage.perplexity, usage.dead_codes

    For an RVQ keep one per level and feed it `indices[..., q]`.
    """

    def __init__(self, num_codes: int, device: torch.device | str | None = None) -> None:
        _check_int("num_codes", num_codes, 2)
        self.num_codes = num_codes
        self.counts = torch.zeros(num_codes, dtype=torch.int64, device=device)

    def update(self, indices: Tensor) -> None:
        """Add indices of any shape; entries -1 (masked or dropped) are skipped."""
        flat = indices.detach().reshape(-1).to(self.counts.device)
        hist = torch.bincount(flat[flat >= 0], minlength=self.num_codes)
        if hist.numel() > self.num_codes:
            raise ValueError(
                f"indices must lie in [-1, {self.num_codes - 1}], got {int(flat.max())}"
            )
        self.counts += hist

    def all_reduce(self) -> None:
        """Sum the histograms of all ranks (a no-op without torch.distributed)."""
        _all_reduce_sum(self.counts)

    def reset(self) -> None:
        self.counts.zero_()

    @property
    def total(self) -> int:
        """Number of tokens counted."""
        return int(self.counts.sum())

    @property
    def usage(self) -> float:
        """Fraction of the codes used at least once."""
        return float((self.counts > 0).float().mean())

    @property
    def perplexity(self) -> float:
        """exp(entropy) of the histogram; 0 when empty."""
        return float(perplexity(self.counts))

    @property
    def dead_codes(self) -> int:
        """Number of codes never used."""
        return int((self.counts == 0).sum())

    def summary(self) -> dict[str, float]:
        """The three numbers for a log line or a report table."""
        return {"usage": self.usage, "perplexity": self.perplexity, "dead_codes": self.dead_codes}
