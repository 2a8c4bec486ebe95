"""The codebook quantiser: nearest codes, straight-through, masks, EMA, dead codes, RVQ, DDP."""

from __future__ import annotations

import math

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from dcmotion.tokenizer.quantizer import (
    CodeUsage,
    ResidualVectorQuantizer,
    VectorQuantizer,
    perplexity,
    squared_distances,
)


def _with_codebook(codes: torch.Tensor, **kwargs) -> VectorQuantizer:
    """A quantiser holding exactly `codes` (K, D), each with EMA count 1 (as after data init)."""
    q = VectorQuantizer(codes.shape[0], codes.shape[1], init="random", **kwargs)
    with torch.no_grad():
        q.vectors.copy_(codes)
        if q.ema:
            q.vector_sum.copy_(codes)
    return q


def _clusters(centres: torch.Tensor, per_cluster: int, std: float) -> tuple[torch.Tensor, ...]:
    """(1, C * per_cluster, D) points around each centre and their (C * per_cluster,) labels."""
    labels = torch.arange(len(centres)).repeat_interleave(per_cluster)
    z = centres[labels] + std * torch.randn(len(labels), centres.shape[1])
    return z[None], labels


SQUARE = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [5.0, 5.0]])


# --- assignment, prototype, straight-through --------------------------------------------------


def test_nearest_code_on_a_hand_made_codebook():
    q = _with_codebook(SQUARE).eval()
    z = torch.tensor([[[0.1, -0.2], [0.9, 0.3], [-0.4, 0.8], [4.0, 6.0], [0.6, 0.1]]])
    out = q(z)
    assert out.indices.tolist() == [[0, 1, 2, 3, 1]]
    assert out.indices.dtype == torch.int64
    d = squared_distances(z, SQUARE)
    assert d.shape == (1, 5, 4)
    assert torch.allclose(d[0, 0], torch.tensor([0.05, 0.85, 1.45, 51.05]))
    assert torch.equal(q.distances(z), d)


def test_prototype_is_the_codebook_row_and_lookup_agrees():
    torch.manual_seed(0)
    q = VectorQuantizer(16, 8, init="random").eval()
    out = q(torch.randn(3, 7, 8))
    assert torch.equal(out.prototype, q.codebook[out.indices])
    assert torch.equal(q.lookup(out.indices), out.prototype)


def test_the_prototype_is_the_closest_code():
    torch.manual_seed(0)
    q = VectorQuantizer(16, 8, init="random").eval()
    z = torch.randn(3, 7, 8)
    out = q(z)
    closest = q.distances(z).min(-1).values
    assert torch.allclose((z - out.prototype).pow(2).sum(-1), closest, atol=1e-5)


def test_straight_through_has_the_prototype_value_and_the_identity_gradient():
    torch.manual_seed(1)
    q = VectorQuantizer(16, 4, init="random").eval()
    z = torch.randn(2, 5, 4, requires_grad=True)
    out = q(z)
    assert torch.allclose(out.straight_through, out.prototype, atol=1e-6)
    weights = torch.randn(2, 5, 4)
    (out.straight_through * weights).sum().backward()
    assert torch.equal(z.grad, weights)
    assert not out.prototype.requires_grad  # EMA codebook: the raw prototype carries no gradient


def test_commitment_loss_is_the_mean_squared_distance_to_the_prototype():
    torch.manual_seed(2)
    q = VectorQuantizer(8, 4, init="random", commitment_weight=0.02).eval()
    z = torch.randn(2, 6, 4, requires_grad=True)
    out = q(z)
    expected = (z - out.prototype).pow(2).mean()
    assert torch.allclose(out.commitment_loss, expected)
    assert out.codebook_loss.item() == 0.0  # EMA learns the codebook
    assert torch.allclose(out.loss, 0.02 * expected)
    out.loss.backward()
    assert torch.allclose(z.grad, 0.02 * 2 * (z - out.prototype).detach() / z.numel())


# --- masks ------------------------------------------------------------------------------------


def test_masked_positions_get_minus_one_zeros_and_no_loss():
    torch.manual_seed(3)
    q = VectorQuantizer(8, 4, init="random").eval()
    z = torch.randn(2, 6, 4)
    mask = torch.ones(2, 6, dtype=torch.bool)
    mask[0, 4:] = False
    mask[1, 1] = False
    z_bad = z.clone()
    z_bad[~mask] = float("nan")  # padding may hold anything; nothing of it may leak
    z_bad.requires_grad_(True)
    out = q(z_bad, mask)
    assert (out.indices[~mask] == -1).all() and (out.indices[mask] >= 0).all()
    assert (out.prototype[~mask] == 0).all() and (out.straight_through[~mask] == 0).all()
    reference = ((z[mask] - q.codebook[out.indices[mask]]) ** 2).mean()
    assert torch.allclose(out.commitment_loss, reference)
    (out.loss + out.straight_through.sum()).backward()
    assert torch.isfinite(z_bad.grad).all() and (z_bad.grad[~mask] == 0).all()


def test_masked_positions_take_no_part_in_init_ema_or_reset():
    torch.manual_seed(4)
    z = torch.randn(3, 10, 4)
    mask = torch.ones(3, 10, dtype=torch.bool)
    mask[:, 7:] = False  # the last three positions of every sequence are padding
    padded = z.clone()
    padded[~mask] = 1e6
    a, b = VectorQuantizer(16, 4).train(), VectorQuantizer(16, 4).train()
    for step in range(4):
        torch.manual_seed(10 + step)  # the same random choices (init, resets) for both
        a(padded, mask)
        torch.manual_seed(10 + step)
        b(z[:, :7].contiguous())
    assert torch.equal(a.codebook, b.codebook)
    assert torch.equal(a.cluster_size, b.cluster_size)


# --- EMA learning -----------------------------------------------------------------------------


def test_one_ema_step_moves_a_code_by_one_minus_decay_toward_its_batch_mean():
    codes = torch.tensor([[0.0, 0.0], [10.0, 10.0]])
    q = _with_codebook(codes, decay=0.9, dead_code_threshold=0.0).train()
    z = torch.tensor([[[1.0, 0.0], [3.0, 2.0], [9.0, 9.0], [11.0, 11.0], [10.0, 13.0]]])
    q(z)
    # code 0: n = 0.9 * 1 + 0.1 * 2, m = 0.9 * (0, 0) + 0.1 * (4, 2)
    # code 1: n = 0.9 * 1 + 0.1 * 3, m = 0.9 * (10, 10) + 0.1 * (30, 33)
    expected = torch.tensor([[0.4 / 1.1, 0.2 / 1.1], [12.0 / 1.2, 12.3 / 1.2]])
    assert torch.allclose(q.codebook, expected, atol=1e-4)  # up to Laplace smoothing (eps 1e-5)
    assert torch.allclose(q.cluster_size, torch.tensor([1.1, 1.2]))


def test_ema_converges_to_the_cluster_means():
    torch.manual_seed(5)
    centres = torch.tensor([[-4.0, 0.0, 0.0], [4.0, 0.0, 0.0], [0.0, 4.0, 0.0], [0.0, 0.0, 4.0]])
    q = _with_codebook(centres + 1.0, decay=0.9).train()  # each code starts off its cluster
    for _ in range(150):
        z, _ = _clusters(centres, 64, std=0.3)
        q(z)
    assert (q.codebook - centres).norm(dim=1).max() < 0.05
    z, labels = _clusters(centres, 64, std=0.3)
    assert torch.equal(q.eval()(z).indices[0], labels)


def test_ema_codebook_has_no_parameters_and_eval_changes_nothing():
    torch.manual_seed(6)
    q = VectorQuantizer(8, 4).train()
    q(torch.randn(2, 8, 4))
    assert list(q.parameters()) == []
    before = {k: v.clone() for k, v in q.state_dict().items()}
    q.eval()(torch.randn(2, 8, 4) * 3)
    assert all(torch.equal(before[k], v) for k, v in q.state_dict().items())


# --- dead-code reset --------------------------------------------------------------------------


def _two_live_six_dead(**kwargs) -> VectorQuantizer:
    centres = 4.0 * torch.eye(8)  # eight clusters on the axes of R^8
    codes = torch.cat([centres[:2], torch.full((6, 8), 100.0)])  # codes 2..7 attract nothing
    return _with_codebook(codes, **kwargs)


def test_dead_codes_are_replaced_by_batch_vectors_and_live_codes_untouched():
    torch.manual_seed(7)
    q = _two_live_six_dead(ema=False).train()  # no EMA, so only the reset can move a code
    live = q.codebook[:2].clone()
    z, _ = _clusters(4.0 * torch.eye(8), 16, std=0.1)
    out = q(z)
    assert out.usage.item() == 2 / 8
    assert torch.equal(q.codebook[:2], live)
    revived = q.codebook[2:]
    is_batch_row = (revived[:, None] == z[0][None]).all(-1).any(-1)
    assert is_batch_row.all()
    assert len({tuple(r.tolist()) for r in revived}) == 6  # drawn without replacement
    assert torch.equal(q.cluster_size[2:], torch.ones(6))  # reset to the threshold


def test_dead_code_reset_raises_usage_with_ema():
    torch.manual_seed(8)
    q = _two_live_six_dead().train()
    centres = 4.0 * torch.eye(8)
    z, _ = _clusters(centres, 32, std=0.1)
    assert q.eval()(z).usage.item() == 2 / 8
    q.train()
    for _ in range(30):
        q(_clusters(centres, 32, std=0.1)[0])
        # a revived code's EMA sum and count agree with its value
        assert torch.allclose(q.vector_sum / q.cluster_size[:, None], q.codebook, atol=1e-3)
    z, _ = _clusters(centres, 32, std=0.1)
    # Usually all eight codes end up used; a revived code can also settle between two clusters
    # and share one, so over 200 seeds usage ended at 1.0, 0.875 or (once) 0.75.
    assert q.eval()(z).usage.item() >= 0.75


def test_threshold_zero_disables_reset():
    torch.manual_seed(9)
    q = _two_live_six_dead(ema=False, dead_code_threshold=0.0).train()
    before = q.codebook.detach().clone()
    q(_clusters(4.0 * torch.eye(8), 16, std=0.1)[0])
    assert torch.equal(q.codebook, before)


# --- initialisation and state -----------------------------------------------------------------


def test_data_init_takes_distinct_batch_vectors_once():
    torch.manual_seed(10)
    q = VectorQuantizer(6, 3, ema=False, dead_code_threshold=0.0).train()
    assert not q.initialized
    z = torch.randn(2, 5, 3)
    q(z)
    assert q.initialized
    rows = z.reshape(-1, 3)
    match = (q.codebook[:, None] == rows[None]).all(-1)
    assert (match.sum(1) == 1).all() and (match.sum(0) <= 1).all()
    first = q.codebook.detach().clone()
    q(torch.randn(2, 5, 3) + 10)  # a second batch does not re-initialise
    assert torch.equal(q.codebook, first)


def test_data_init_tiles_with_small_noise_when_the_batch_is_small():
    torch.manual_seed(11)
    q = VectorQuantizer(10, 4, ema=False, dead_code_threshold=0.0).train()
    z = torch.randn(1, 3, 4)
    q(z)
    d = squared_distances(q.codebook.detach(), z[0]).sqrt()  # (10, 3)
    assert (d.min(1).values < 0.05).all()  # every code is a copy of a batch vector
    exact = (q.codebook[:, None] == z[0][None]).all(-1)  # (10, 3)
    assert (exact.sum(0) == 1).all()  # every batch vector is one code exactly, the rest noisy
    assert torch.unique(q.codebook.detach(), dim=0).shape[0] == 10


def test_ema_data_init_with_as_many_distinct_vectors_as_codes_is_the_batch():
    torch.manual_seed(12)
    q = VectorQuantizer(8, 4).train()
    z = torch.randn(1, 8, 4) * 5
    q(z)  # each code is initialised on one vector, which it then attracts alone
    d = squared_distances(q.codebook, z[0])
    assert torch.equal(d.argmin(1).sort().values, torch.arange(8))  # a permutation of the batch
    assert torch.allclose(d.min(1).values, torch.zeros(8), atol=1e-4)  # up to Laplace smoothing


def test_eval_before_data_init_warns():
    q = VectorQuantizer(4, 2).eval()
    with pytest.warns(UserWarning, match="before any training forward"):
        q(torch.randn(1, 3, 2))
    assert not q.initialized


def test_state_dict_round_trip_keeps_codebook_and_init_flag():
    torch.manual_seed(13)
    q = VectorQuantizer(16, 4).train()
    for _ in range(3):
        q(torch.randn(2, 10, 4))
    copy = VectorQuantizer(16, 4)
    assert not copy.initialized
    copy.load_state_dict(q.state_dict())
    assert copy.initialized
    z = torch.randn(3, 5, 4)
    a, b = q.eval()(z), copy.eval()(z)
    assert torch.equal(a.indices, b.indices) and torch.equal(a.prototype, b.prototype)
    # training goes on identically: no second init in the loaded copy
    q.train(), copy.train()
    torch.manual_seed(14)
    q(z)
    torch.manual_seed(14)
    copy(z)
    assert torch.equal(q.codebook, copy.codebook)


def test_random_init_is_standard_normal_and_initialised():
    torch.manual_seed(15)
    q = VectorQuantizer(4096, 8, init="random")
    assert q.initialized
    assert abs(q.codebook.mean().item()) < 0.05 and abs(q.codebook.std().item() - 1.0) < 0.05


# --- loss-based codebook (ema=False) ----------------------------------------------------------


def test_gradient_codebook_learns_by_the_codebook_loss():
    torch.manual_seed(16)
    centres = torch.tensor([[-3.0, 0.0], [3.0, 0.0]])
    q = _with_codebook(centres + 1.0, ema=False, dead_code_threshold=0.0).train()
    assert [name for name, _ in q.named_parameters()] == ["vectors"]
    opt = torch.optim.SGD(q.parameters(), lr=0.5)
    z, _ = _clusters(centres, 32, std=0.1)
    first = None
    for _ in range(50):
        out = q(z)
        assert out.prototype.requires_grad and out.codebook_loss > 0
        first = out.codebook_loss.item() if first is None else first
        opt.zero_grad()
        out.loss.backward()
        opt.step()
    assert out.codebook_loss.item() < 0.05 * first
    assert (q.codebook - centres).norm(dim=1).max() < 0.1


def test_gradient_codebook_survives_a_reset_during_forward():
    torch.manual_seed(17)
    q = _two_live_six_dead(ema=False).train()
    z = _clusters(4.0 * torch.eye(8), 8, std=0.1)[0].requires_grad_(True)
    out = q(z)  # resets codes 2..7 in place after the prototype was looked up
    (out.loss + out.prototype.sum()).backward()
    assert q.vectors.grad is not None and torch.isfinite(z.grad).all()


# --- perplexity and usage ---------------------------------------------------------------------


@pytest.mark.parametrize("k", [1, 2, 5, 64])
def test_perplexity_of_uniform_use_of_k_codes_is_k(k):
    counts = torch.zeros(100)
    counts[:k] = 7
    assert math.isclose(perplexity(counts).item(), k, rel_tol=1e-5)


def test_perplexity_known_answers():
    assert perplexity(torch.zeros(8)).item() == 0.0
    # p = (1/2, 1/4, 1/4): H = 1.5 ln 2, perplexity 2^1.5
    assert math.isclose(perplexity(torch.tensor([2.0, 1.0, 1.0, 0.0])).item(), 2**1.5, rel_tol=1e-5)


def test_forward_reports_batch_perplexity_and_usage():
    codes = torch.arange(8.0)[:, None] * torch.ones(1, 2) * 10
    q = _with_codebook(codes).eval()
    z = codes[[0, 1, 2, 3] * 5][None]  # four of eight codes, each used five times
    out = q(z)
    assert math.isclose(out.perplexity.item(), 4.0, rel_tol=1e-5)
    assert out.usage.item() == 0.5


def test_code_usage_accumulates_over_batches():
    usage = CodeUsage(8)
    usage.update(torch.tensor([[0, 1, -1], [1, 0, -1]]))
    usage.update(torch.tensor([[2, 3, 2, 3]]))
    assert usage.total == 8 and usage.counts.tolist() == [2, 2, 2, 2, 0, 0, 0, 0]
    assert usage.summary() == {"usage": 0.5, "perplexity": pytest.approx(4.0), "dead_codes": 4}
    with pytest.raises(ValueError, match=r"\[-1, 7\]"):
        usage.update(torch.tensor([8]))
    usage.reset()
    assert usage.total == 0 and usage.perplexity == 0.0 and usage.dead_codes == 8


# --- residual quantisation --------------------------------------------------------------------


def test_more_levels_reduce_the_reconstruction_error():
    torch.manual_seed(18)
    rvq = ResidualVectorQuantizer(4, 32, 6, quantize_dropout_prob=0.0).train()
    for _ in range(20):
        rvq(torch.randn(8, 16, 6))
    z = torch.randn(8, 16, 6)
    out = rvq.eval()(z)
    errors = [z.pow(2).mean().item()]
    errors += [(z - rvq.lookup(out.indices, levels=k)).pow(2).mean().item() for k in range(1, 5)]
    assert all(later < earlier for earlier, later in zip(errors, errors[1:])), errors
    assert torch.allclose(rvq.lookup(out.indices), out.prototype, atol=1e-6)


def test_each_level_quantises_the_residual_of_the_levels_before():
    torch.manual_seed(19)
    rvq = ResidualVectorQuantizer(3, 8, 4, quantize_dropout_prob=0.0).train()
    rvq(torch.randn(4, 8, 4))
    z = torch.randn(2, 5, 4)
    out = rvq.eval()(z)
    residual = z
    for q in range(3):
        expected = rvq.level(q).eval()(residual).indices
        assert torch.equal(out.indices[..., q], expected)
        residual = residual - rvq.level(q).lookup(expected)


def test_rvq_straight_through_and_commitment_gradients_reach_z():
    torch.manual_seed(20)
    rvq = ResidualVectorQuantizer(2, 8, 4, quantize_dropout_prob=0.0).train()
    rvq(torch.randn(4, 8, 4))
    z = torch.randn(2, 5, 4, requires_grad=True)
    out = rvq.eval()(z)
    assert torch.allclose(out.straight_through, out.prototype, atol=1e-6)
    out.straight_through.sum().backward()
    assert torch.equal(z.grad, torch.ones_like(z))  # once, not once per level
    z.grad = None
    out = rvq(z)
    out.loss.backward()
    assert z.grad.abs().sum() > 0
    assert torch.allclose(out.loss, out.level_loss.mean())


def test_quantize_dropout_keeps_a_prefix_of_levels():
    torch.manual_seed(21)
    rvq = ResidualVectorQuantizer(4, 8, 4, quantize_dropout_prob=1.0).train()
    seen = set()
    for _ in range(40):
        out = rvq(torch.randn(2, 6, 4))
        k = out.num_active_levels
        seen.add(k)
        assert (out.indices[..., :k] >= 0).all() and (out.indices[..., k:] == -1).all()
        assert (out.level_commitment_loss[k:] == 0).all() and (out.perplexity[k:] == 0).all()
    assert seen == {1, 2, 3, 4}
    assert rvq.eval()(torch.randn(2, 6, 4)).num_active_levels == 4  # never in eval


def test_quantize_dropout_probability_is_per_forward():
    torch.manual_seed(22)
    rvq = ResidualVectorQuantizer(4, 8, 4, quantize_dropout_prob=0.2).train()
    cut = sum(rvq(torch.randn(1, 4, 4)).num_active_levels < 4 for _ in range(400))
    # P(fewer than 4 levels) = 0.2 * 3/4 = 0.15; 400 draws: mean 60, std ~7
    assert 35 < cut < 85


def test_rvq_lookup_treats_minus_one_as_zero():
    torch.manual_seed(23)
    rvq = ResidualVectorQuantizer(3, 8, 4, quantize_dropout_prob=0.0).train()
    rvq(torch.randn(4, 8, 4))
    out = rvq.eval()(torch.randn(2, 5, 4))
    dropped = out.indices.clone()
    dropped[..., 2] = -1
    assert torch.allclose(rvq.lookup(dropped), rvq.lookup(out.indices, levels=2))
    assert torch.equal(rvq.lookup(torch.full((2, 5, 3), -1)), torch.zeros(2, 5, 4))
    with pytest.raises(ValueError, match="levels"):
        rvq.lookup(out.indices, levels=0)
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        rvq.lookup(out.indices[..., :2])


def test_rvq_masks_every_level():
    torch.manual_seed(24)
    rvq = ResidualVectorQuantizer(3, 8, 4, quantize_dropout_prob=0.0).train()
    mask = torch.tensor([[True, True, False], [True, False, False]])
    out = rvq(torch.randn(2, 3, 4), mask)
    assert (out.indices[~mask] == -1).all() and (out.indices[mask] >= 0).all()
    assert (out.prototype[~mask] == 0).all()


def test_shared_codebook_is_one_quantiser():
    torch.manual_seed(25)
    rvq = ResidualVectorQuantizer(3, 8, 4, shared_codebook=True, quantize_dropout_prob=0.0)
    assert len(rvq.quantizers) == 1 and rvq.level(0) is rvq.level(2)
    rvq.train()(torch.randn(4, 8, 4))
    books = rvq.codebooks
    assert books.shape == (3, 8, 4) and torch.equal(books[0], books[2])
    separate = ResidualVectorQuantizer(3, 8, 4)
    assert len(separate.quantizers) == 3


def test_rvq_passes_quantiser_options_to_every_level():
    rvq = ResidualVectorQuantizer(2, 8, 4, ema=False, decay=0.5, commitment_weight=0.02)
    assert all(not q.ema and q.decay == 0.5 and q.commitment_weight == 0.02 for q in rvq.quantizers)
    assert len(list(rvq.parameters())) == 2


# --- arguments --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"num_codes": 1}, "num_codes must be an integer >= 2, got 1"),
        ({"num_codes": 2.5}, "num_codes"),
        ({"dim": 0}, "dim must be an integer >= 1, got 0"),
        ({"decay": 1.0}, r"decay must be a number in the open interval \(0, 1\), got 1.0"),
        ({"decay": 0.0}, "decay"),
        ({"init": "kmeans"}, r"init must be one of \('data', 'random'\), got 'kmeans'"),
        ({"dead_code_threshold": -1.0}, "dead_code_threshold"),
        ({"eps": 0.0}, "eps must be a number > 0"),
        ({"commitment_weight": -0.1}, "commitment_weight"),
    ],
)
def test_bad_arguments_are_rejected_with_the_value(kwargs, message):
    args = {"num_codes": 8, "dim": 4} | kwargs
    with pytest.raises(ValueError, match=message):
        VectorQuantizer(args.pop("num_codes"), args.pop("dim"), **args)


def test_bad_inputs_and_rvq_arguments_are_rejected():
    q = VectorQuantizer(8, 4, init="random")
    with pytest.raises(ValueError, match=r"\(B, N, 4\)"):
        q(torch.randn(2, 3, 5))
    with pytest.raises(ValueError, match="bool mask"):
        q(torch.randn(2, 3, 4), torch.ones(2, 3))
    with pytest.raises(ValueError, match="num_levels must be an integer >= 1, got 0"):
        ResidualVectorQuantizer(0, 8, 4)
    with pytest.raises(ValueError, match=r"quantize_dropout_prob must be a probability in \[0,"):
        ResidualVectorQuantizer(2, 8, 4, quantize_dropout_prob=1.5)
    with pytest.raises(ValueError, match="decay"):
        ResidualVectorQuantizer(2, 8, 4, decay=2.0)


# --- distributed: identical codebooks on every rank -------------------------------------------


def _ddp_worker(rank: int, world_size: int, init_file: str, out_dir: str) -> None:
    torch.set_num_threads(1)
    dist.init_process_group(
        "gloo", init_method=f"file://{init_file}", rank=rank, world_size=world_size
    )
    try:
        torch.manual_seed(100 + rank)  # different data and different local RNG on every rank
        vq = VectorQuantizer(16, 4, decay=0.9).train()  # data init; 15-24 tokens: many resets
        gradient_vq = VectorQuantizer(16, 4, ema=False).train()
        rvq = ResidualVectorQuantizer(3, 8, 4, quantize_dropout_prob=0.5).train()
        usage = CodeUsage(16)
        for _ in range(6):
            z = torch.randn(3 + rank, 8, 4) * (1 + rank)
            mask = torch.rand(z.shape[:2]) > 0.25
            usage.update(vq(z, mask).indices)
            gradient_vq(z, mask)
            rvq(z, mask)
        local_counts = usage.counts.clone()
        usage.all_reduce()

        # The EMA count after one step is decay * 1 + (1 - decay) * (counts of all ranks).
        torch.manual_seed(0)
        fixed = VectorQuantizer(8, 4, decay=0.9, dead_code_threshold=0.0, init="random")
        torch.manual_seed(200 + rank)
        z = torch.randn(2, 5, 4)
        step_counts = CodeUsage(8)
        step_counts.update(fixed.eval()(z).indices)
        step_counts.all_reduce()
        fixed.train()(z)
        expected = 0.9 + 0.1 * step_counts.counts.float()
        torch.save(
            {
                "vq": vq.state_dict(),
                "gradient_vq": gradient_vq.state_dict(),
                "rvq": rvq.state_dict(),
                "local_counts": local_counts,
                "usage": usage.counts,
                "fixed_ok": torch.allclose(fixed.cluster_size, expected),
            },
            f"{out_dir}/rank{rank}.pt",
        )
    finally:
        dist.destroy_process_group()


def test_ddp_ranks_keep_bit_identical_codebooks(tmp_path):
    mp.spawn(_ddp_worker, args=(2, str(tmp_path / "init"), str(tmp_path)), nprocs=2, join=True)
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1))
    for name in ("vq", "gradient_vq", "rvq"):
        assert r0[name].keys() == r1[name].keys()
        for key, value in r0[name].items():
            assert torch.equal(value, r1[name][key]), f"{name}.{key} differs between ranks"
    assert r0["vq"]["initialized"] and r0["rvq"]["quantizers.0.initialized"]
    assert not torch.equal(r0["local_counts"], r1["local_counts"])  # the ranks saw different data
    assert torch.equal(r0["usage"], r0["local_counts"] + r1["local_counts"])
    assert r0["fixed_ok"] and r1["fixed_ok"]
