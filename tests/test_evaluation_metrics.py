"""Evaluation metrics: known answers for FID, R-precision, MM Dist, Diversity, MultiModality,
the confidence interval, MPJPE and the physical-plausibility measures, and clear errors on bad
input."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import special_ortho_group

from dcmotion.evaluation import (
    DEFAULT_FOOT_JOINTS,
    activation_statistics,
    diversity,
    fid,
    fid_from_embeddings,
    floating,
    foot_skating,
    format_mean_ci,
    ground_penetration,
    jerk,
    mean_confidence_interval,
    mm_dist,
    mpjpe,
    multimodality,
    per_joint_error,
    r_precision,
    skating_entries,
    text_motion_matching,
)
from dcmotion.motion import T2M
from tests.conftest import HUMANML3D_REF, require

FPS = T2M.fps
J = T2M.num_joints


# --- FID ---------------------------------------------------------------------------------------


def _closed_form_fid(mu1, var1, mu2, var2):
    """||mu1 - mu2||² + Tr(S1 + S2 - 2 (S1 S2)^½) for covariances sharing an eigenbasis."""
    return float(((mu1 - mu2) ** 2).sum() + (var1 + var2 - 2 * np.sqrt(var1 * var2)).sum())


def test_fid_of_identical_sets_is_zero():
    x = np.random.default_rng(0).normal(size=(500, 16))
    assert abs(fid_from_embeddings(x, x)) < 1e-6
    # Fewer samples than dimensions: singular covariances, still 0 up to sqrtm's accuracy on a
    # singular matrix (relative to the total variance, about 64 here).
    y = np.random.default_rng(1).normal(size=(20, 64))
    assert abs(fid_from_embeddings(y, y)) < 1e-6 * np.trace(np.cov(y, rowvar=False))


def test_fid_matches_the_closed_form_for_gaussians_with_known_covariances():
    rng = np.random.default_rng(2)
    d = 6
    mu1, mu2 = rng.normal(size=d), rng.normal(size=d) + 1.0
    var1, var2 = rng.uniform(0.2, 2.0, d), rng.uniform(0.2, 2.0, d)
    expected = _closed_form_fid(mu1, var1, mu2, var2)
    assert fid(mu1, np.diag(var1), mu2, np.diag(var2)) == pytest.approx(expected, rel=1e-9)
    # The same covariances in a rotated basis: the distance does not depend on the basis.
    q = special_ortho_group.rvs(d, random_state=3)
    s1, s2 = q @ np.diag(var1) @ q.T, q @ np.diag(var2) @ q.T
    assert fid(q @ mu1, s1, q @ mu2, s2) == pytest.approx(expected, rel=1e-8)


def test_fid_from_samples_approaches_the_population_value():
    rng = np.random.default_rng(4)
    d, n = 4, 40_000
    mu1, mu2 = np.zeros(d), np.full(d, 0.5)
    var1, var2 = np.array([1.0, 0.5, 2.0, 1.0]), np.array([0.3, 0.5, 1.0, 2.0])
    a = mu1 + rng.normal(size=(n, d)) * np.sqrt(var1)
    b = mu2 + rng.normal(size=(n, d)) * np.sqrt(var2)
    expected = _closed_form_fid(mu1, var1, mu2, var2)
    assert fid_from_embeddings(a, b) == pytest.approx(expected, abs=0.05)
    mu, sigma = activation_statistics(a)
    assert np.allclose(sigma, np.cov(a, rowvar=False))  # ddof 1, as the reference


def test_fid_rejects_covariances_that_are_not_positive_semidefinite():
    with pytest.raises(ValueError, match="imaginary component"):
        fid(np.zeros(2), np.diag([1.0, -1.0]), np.zeros(2), np.eye(2))


def test_fid_retries_with_eps_when_the_square_root_is_not_finite(monkeypatch):
    import dcmotion.evaluation.metrics as metrics

    calls = []

    def flaky_sqrtm(a):
        calls.append(a.copy())
        return np.full_like(a, np.nan) if len(calls) == 1 else np.real(sqrtm(a))

    from scipy.linalg import sqrtm

    monkeypatch.setattr(metrics, "sqrtm", flaky_sqrtm)
    with pytest.warns(RuntimeWarning, match="adding 1e-06"):
        value = fid(np.zeros(2), np.eye(2), np.zeros(2), np.eye(2))
    assert len(calls) == 2 and np.allclose(calls[1], (1 + 1e-6) ** 2 * np.eye(2))
    # As in the reference, only the square root sees the offset: a bias of -2 * D * eps.
    assert value == pytest.approx(-2 * 2 * 1e-6, abs=1e-12)


def test_fid_rejects_bad_input():
    with pytest.raises(ValueError, match="non-finite"):
        fid_from_embeddings(np.array([[0.0, np.nan], [1.0, 2.0]]), np.ones((3, 2)))
    with pytest.raises(ValueError, match=r"expected \(3, 3\)"):
        fid(np.zeros(3), np.eye(2), np.zeros(3), np.eye(3))
    with pytest.raises(ValueError, match="at least 2 samples"):
        activation_statistics(np.ones((1, 4)))
    with pytest.raises(ValueError, match="sizes differ"):
        fid_from_embeddings(np.random.rand(5, 3), np.random.rand(5, 4))


# --- R-precision and MM Dist -------------------------------------------------------------------


def test_perfectly_matched_embeddings_are_always_retrieved_first():
    emb = np.random.default_rng(5).normal(size=(32 * 4, 8))
    out = text_motion_matching(emb, emb)
    assert np.array_equal(out["r_precision"], [1.0, 1.0, 1.0])
    assert out["mm_dist"] == 0.0 and out["num_samples"] == 128 and out["num_dropped"] == 0


def test_random_embeddings_give_chance_level_k_over_32():
    rng = np.random.default_rng(6)
    n = 32 * 300
    top = r_precision(rng.normal(size=(n, 16)), rng.normal(size=(n, 16)))
    chance = np.arange(1, 4) / 32
    stderr = np.sqrt(chance * (1 - chance) / n)
    assert np.all(np.abs(top - chance) < 4 * stderr), (top, chance)


def test_known_ranks_and_distance_on_a_line():
    # text i at i, motion i at i + 0.6: motion i - 1 (0.4 away) beats motion i (0.6 away),
    # except for the first text of each batch of 32, whose motion i - 1 is in another batch.
    pos = np.arange(64, dtype=float)[:, None]
    out = text_motion_matching(pos, pos + 0.6)
    assert np.allclose(out["r_precision"], [2 / 64, 1.0, 1.0])
    assert out["mm_dist"] == pytest.approx(0.6)


def _reference_matching(text, motion, batch=32, top_k=3):
    """T2M final_evaluations.py's loop, step by step: the expanded distance formula, argsort of
    each row, cumulative top-k hits, sums divided by the sample count."""
    hits, trace, count = np.zeros(top_k), 0.0, 0
    for start in range(0, len(text) // batch * batch, batch):
        t, m = text[start : start + batch], motion[start : start + batch]
        d2 = -2 * t @ m.T + (t**2).sum(1, keepdims=True) + (m**2).sum(1)
        dist = np.sqrt(d2)
        trace += np.trace(dist)
        order = np.argsort(dist, axis=1)
        correct = np.zeros(batch, dtype=bool)
        for k in range(top_k):
            correct |= order[:, k] == np.arange(batch)
            hits[k] += correct.sum()
        count += batch
    return hits / count, trace / count


def test_matching_agrees_with_the_reference_loop():
    rng = np.random.default_rng(9)
    text = rng.normal(size=(32 * 20 + 7, 16))
    motion = text + rng.normal(scale=1.5, size=text.shape)  # correlated, so ranks vary
    top, trace = _reference_matching(text, motion)
    out = text_motion_matching(text, motion)
    assert np.array_equal(out["r_precision"], top) and 0.1 < top[0] < 0.9
    assert out["mm_dist"] == pytest.approx(trace, rel=1e-12)


def test_mm_dist_is_the_mean_matched_distance_over_full_batches_only():
    rng = np.random.default_rng(7)
    text = rng.normal(size=(70, 5))
    offset = rng.normal(size=5)
    motion = text + 0.5 * offset / np.linalg.norm(offset)
    motion[64:] += 100.0  # the 6 pairs past the last full batch are dropped
    assert mm_dist(text, motion) == pytest.approx(0.5)
    out = text_motion_matching(text, motion)
    assert out["num_samples"] == 64 and out["num_dropped"] == 6


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), shift=st.floats(-10, 10))
def test_matching_is_invariant_to_rigid_motions_of_the_embedding_space(seed, shift):
    rng = np.random.default_rng(seed)
    text, motion = rng.normal(size=(64, 4)), rng.normal(size=(64, 4))
    q = special_ortho_group.rvs(4, random_state=seed % 1000)
    a = text_motion_matching(text, motion)
    b = text_motion_matching(text @ q + shift, motion @ q + shift)
    assert np.array_equal(a["r_precision"], b["r_precision"])
    assert a["mm_dist"] == pytest.approx(b["mm_dist"])


def test_matching_accepts_torch_and_rejects_bad_input():
    emb = torch.randn(64, 8)
    assert np.allclose(r_precision(emb, emb), 1.0)
    with pytest.raises(ValueError, match="at least one full batch of 32"):
        r_precision(np.ones((31, 8)), np.ones((31, 8)))
    with pytest.raises(ValueError, match="matched pair"):
        r_precision(np.ones((64, 8)), np.ones((64, 7)))
    with pytest.raises(ValueError, match="top_k"):
        r_precision(np.ones((64, 8)), np.ones((64, 8)), top_k=33)
    bad = np.ones((64, 8))
    bad[3, 2] = np.nan
    with pytest.raises(ValueError, match=r"motion_emb: 1 non-finite value.*\(3, 2\)"):
        mm_dist(np.ones((64, 8)), bad)


# --- Diversity and MultiModality ---------------------------------------------------------------


def test_diversity_of_two_clusters_is_half_their_distance_on_average():
    # Half the points at A, half at B, 3 apart: a random pair is 0 or 3 apart, each with p 1/2.
    points = np.zeros((1000, 4))
    points[500:, 0] = 3.0
    values = [diversity(points, seed=s) for s in range(100)]
    assert all(np.isclose(v * 300 / 3.0, round(v * 300 / 3.0)) for v in values)
    assert np.mean(values) == pytest.approx(1.5, abs=0.015)  # 5 standard errors
    assert diversity(np.ones((300, 4))) == 0.0
    assert diversity(points, seed=3) == diversity(points, seed=np.random.default_rng(3))


def test_diversity_needs_num_pairs_samples():
    with pytest.raises(ValueError, match="num_pairs=300.*only 299"):
        diversity(np.ones((299, 4)))
    assert diversity(np.ones((100, 4)), num_pairs=100) == 0.0
    with pytest.raises(ValueError, match=r"\(N, D\)"):
        diversity(np.ones(400))


def test_multimodality_of_equidistant_repeats():
    # Prompt p's repeats are vertices of a regular simplex with edge c_p, so a pair of repeats is
    # c_p apart unless both indices coincide (p 1/30): the mean is mean(c) * (1 - 1/30).
    scales = np.array([1.0, 3.0])
    emb = scales[:, None, None] * np.eye(30)[None] / np.sqrt(2)  # (2, 30, 30)
    values = [multimodality(emb, seed=s) for s in range(300)]
    for v in values:  # one shared draw for every prompt: v = mean(c) * distinct pairs / 10
        assert np.isclose(v / 2.0 * 10, round(v / 2.0 * 10))
    assert np.mean(values) == pytest.approx(2.0 * (1 - 1 / 30), abs=0.025)
    assert multimodality(np.ones((5, 30, 3))) == 0.0


def test_multimodality_rejects_bad_shapes():
    with pytest.raises(ValueError, match="num_repeats >= 2"):
        multimodality(np.ones((10, 1, 8)), num_pairs=1)
    with pytest.raises(ValueError, match="num_pairs=10.*num_repeats=5"):
        multimodality(np.ones((10, 5, 8)))
    with pytest.raises(ValueError, match="3-d array"):
        multimodality(np.ones((10, 8)))
    with pytest.raises(ValueError, match="non-finite"):
        multimodality(np.full((2, 30, 4), np.inf))


# --- Summary statistics ------------------------------------------------------------------------


def test_mean_confidence_interval_is_196_population_std_over_sqrt_n():
    mean, ci = mean_confidence_interval([1.0, 2.0, 3.0, 4.0])
    assert mean == 2.5
    assert ci == pytest.approx(1.96 * np.sqrt(1.25) / 2)  # np.std ddof 0 = sqrt(1.25)
    means, cis = mean_confidence_interval(np.array([[1.0, 10.0], [3.0, 10.0]]))
    assert np.allclose(means, [2.0, 10.0]) and np.allclose(cis, [1.96 / np.sqrt(2), 0.0])
    _, ci99 = mean_confidence_interval([1.0, 2.0, 3.0, 4.0], confidence=0.99)
    assert ci99 == pytest.approx(2.5758293 * np.sqrt(1.25) / 2)
    assert format_mean_ci(mean, ci) == "2.500±1.096"
    assert format_mean_ci(0.04123, 0.0021, digits=3) == "0.041±0.002"


def test_mean_confidence_interval_rejects_bad_input():
    with pytest.raises(ValueError, match="n >= 1"):
        mean_confidence_interval([])
    with pytest.raises(ValueError, match="non-finite"):
        mean_confidence_interval([0.5, np.nan])
    with pytest.raises(ValueError, match="confidence"):
        mean_confidence_interval([0.5, 0.6], confidence=95)
    with pytest.raises(ValueError, match="negative"):
        format_mean_ci(0.5, -0.1)


# --- MPJPE -------------------------------------------------------------------------------------


def _pose_sequence(batch=2, frames=10, seed=8):
    return np.random.default_rng(seed).normal(size=(batch, frames, J, 3))


def test_mpjpe_in_millimetres_after_root_alignment():
    true = _pose_sequence()
    pred = true.copy()
    pred[..., 1:, 0] += 0.01  # every joint but the root 1 cm off
    assert mpjpe(pred, true) == pytest.approx(10.0 * (J - 1) / J)
    errors = per_joint_error(pred, true)
    assert errors.shape == (J,) and errors[0] == 0.0 and np.allclose(errors[1:], 10.0)
    moved = true + np.array([0.1, 0.0, 0.0])  # a global translation
    assert mpjpe(moved, true) == pytest.approx(0.0, abs=1e-9)
    assert mpjpe(moved, true, align_root=False) == pytest.approx(100.0)
    single = mpjpe(torch.from_numpy(pred[0]), torch.from_numpy(true[0]))
    assert single == pytest.approx(mpjpe(pred[:1], true[:1]))


def test_mpjpe_is_frame_weighted_over_the_mask():
    true = np.zeros((2, 40, J, 3))
    pred = true.copy()
    pred[0, :, 1:, 1] = 0.010 * J / (J - 1)  # 10 mm per frame after averaging joints
    pred[1, :, 1:, 1] = 0.020 * J / (J - 1)  # 20 mm per frame
    mask = np.zeros((2, 40), dtype=bool)
    mask[0, :10], mask[1, :30] = True, True
    pred[0, 10:] = 5.0  # garbage past the clip length
    assert mpjpe(pred, true, mask=mask) == pytest.approx((10 * 10 + 30 * 20) / 40)


def test_mpjpe_sums_over_batches_give_the_mpjpe_of_all_of_them():
    """The training stages' validation adds (sum, frames) over batches; torch input works."""
    from dcmotion.evaluation.metrics import mpjpe_sum

    true = np.zeros((2, 40, J, 3))
    pred = true.copy()
    pred[0, :, 1:, 1] = 0.010 * J / (J - 1)
    pred[1, :, 1:, 1] = 0.020 * J / (J - 1)
    mask = np.zeros((2, 40), dtype=bool)
    mask[0, :10], mask[1, :30] = True, True
    parts = [
        mpjpe_sum(
            torch.from_numpy(pred[i : i + 1]),
            torch.from_numpy(true[i : i + 1]),
            torch.from_numpy(mask[i : i + 1]),
        )
        for i in range(2)
    ]
    assert parts[0] == (pytest.approx(10 * 0.010), 10) and parts[1][1] == 30
    total = sum(p[0] for p in parts) / sum(p[1] for p in parts) * 1000
    assert total == pytest.approx(mpjpe(pred, true, mask=mask))


def test_mpjpe_rejects_bad_input():
    true = _pose_sequence()
    with pytest.raises(ValueError, match="shapes differ"):
        mpjpe(true[:, :5], true)
    with pytest.raises(ValueError, match=r"mask: expected shape \(2, 10\)"):
        mpjpe(true, true, mask=np.ones((2, 9), dtype=bool))
    with pytest.raises(ValueError, match="no valid frame"):
        mpjpe(true, true, mask=np.zeros((2, 10), dtype=bool))
    nan = true.copy()
    nan[1, 4, 7, 2] = np.nan
    with pytest.raises(ValueError, match=r"pred_joints: 1 non-finite.*\(1, 4, 7, 2\)"):
        mpjpe(nan, true)
    with pytest.raises(ValueError, match=r"\(B, T, J, 3\)"):
        mpjpe(true[..., :2], true[..., :2])


# --- Physical plausibility ---------------------------------------------------------------------


def _standing(frames=41, height=1.0):
    """All joints `height` m up except the two toe joints, planted at y = 0 and x = ±0.1."""
    joints = np.zeros((frames, J, 3))
    joints[..., 1] = height
    left, right = DEFAULT_FOOT_JOINTS
    joints[:, left] = [0.1, 0.0, 0.0]
    joints[:, right] = [-0.1, 0.0, 0.0]
    return joints


def test_default_foot_joints_are_the_t2m_toes():
    assert [T2M.joint_names[j] for j in DEFAULT_FOOT_JOINTS] == ["left_foot", "right_foot"]


def test_planted_feet_do_not_skate():
    out = foot_skating(_standing())
    assert out == {"skate_ratio": 0.0, "skate_speed": 0.0}


def test_a_foot_sliding_on_the_ground_skates_at_its_speed():
    joints = _standing(frames=41)
    left = DEFAULT_FOOT_JOINTS[0]
    joints[:, left, 0] += 1.0 * np.arange(41) / FPS  # 1 m/s along x, at ground height
    assert foot_skating(joints)["skate_ratio"] == 1.0
    # With no speed averaging, the contact-weighted speed is (1 m/s + 0 m/s) / 2 feet.
    assert foot_skating(joints, window=1)["skate_speed"] == pytest.approx(0.5)


def test_skating_entries_are_the_ones_the_ratio_counts_with_their_speed_and_height():
    joints = _standing(frames=41)
    left, right = DEFAULT_FOOT_JOINTS
    joints[:, left, 0] += 1.0 * np.arange(41) / FPS  # a stance sliding at 1 m/s, 1 cm up
    joints[:, left, 1] = 0.01
    # a low swing at 3 m/s over the first 19 frame pairs, 4 cm up, then a still stance
    joints[:, right, 2] += 3.0 * np.minimum(np.arange(41), 19) / FPS
    joints[:20, right, 1] = 0.04
    out = skating_entries(joints)
    # the left foot skates on all 40 pairs; the right on its 19 moving ones (the window-5
    # average at their ends is still 3 m/s * 3/5 > 0.5 m/s)
    assert int(np.isclose(out["speed"], 1.0).sum()) == 40
    swing = out["speed"] > 2
    assert int(swing.sum()) == 19
    np.testing.assert_allclose(out["speed"][swing], 3.0)
    np.testing.assert_allclose(out["height"][swing], 0.04)
    np.testing.assert_allclose(out["height"][~swing], 0.01)
    # the ratio counts a pair once when any foot skates
    assert foot_skating(joints)["skate_ratio"] == 1.0
    batch = np.stack([joints, _standing(frames=41)])
    assert len(skating_entries(batch, lengths=[41, 30])["speed"]) == 59
    assert len(skating_entries(_standing())["speed"]) == 0


def test_skating_speed_average_is_zero_padded_at_the_clip_ends_as_in_gmd():
    # 0.6 m/s: above the 0.5 m/s threshold, but the window-5 average of the two end pairs at
    # each side sees zeros (3/5 and 4/5 of 0.6 = 0.36 and 0.48), so 4 of 40 pairs do not skate.
    joints = _standing(frames=41)
    joints[:, DEFAULT_FOOT_JOINTS[1], 2] += 0.6 * np.arange(41) / FPS
    assert foot_skating(joints)["skate_ratio"] == pytest.approx(36 / 40)


def test_a_lifted_foot_moving_fast_is_not_skating():
    joints = _standing()
    left = DEFAULT_FOOT_JOINTS[0]
    joints[:, left, 1] = 0.05  # exactly at the contact threshold: not in contact
    joints[:, left, 0] += 2.0 * np.arange(len(joints)) / FPS
    assert foot_skating(joints)["skate_ratio"] == 0.0
    # The floor moved up with the body: the same answer with floor_height.
    assert foot_skating(joints + [0, 0.5, 0], floor_height=0.5)["skate_ratio"] == 0.0


def test_physical_metrics_skip_frames_past_the_lengths():
    clean = _standing(frames=30)
    batch = np.stack([clean, clean])
    batch[1, 20:] = -3.0  # padding: deep below the floor and jumping around
    assert foot_skating(batch, lengths=[30, 20])["skate_ratio"] == 0.0
    assert ground_penetration(batch, lengths=np.array([30, 20])) == 0.0
    assert ground_penetration(batch) > 0.0


def test_ground_penetration_is_the_mean_depth_of_the_lowest_joint():
    joints = _standing(frames=40)
    joints[:20, DEFAULT_FOOT_JOINTS[0], 1] = -0.03  # 3 cm below the floor for half the clip
    assert ground_penetration(joints) == pytest.approx(0.015)
    assert ground_penetration(joints, floor_height=-0.03) == 0.0
    batch = np.stack([joints, _standing(frames=40)])
    assert ground_penetration(batch) == pytest.approx(0.0075)  # mean over clips


def test_floating_counts_frames_whose_lowest_joint_is_above_the_threshold():
    joints = _standing(frames=40)
    joints[:, list(DEFAULT_FOOT_JOINTS), 1] = 0.02  # planted toes sit 2 cm up: not floating
    joints[:10, :, 1] += 0.2  # lifted 20 cm for 10 frames: lowest joint at 0.22 m
    assert floating(joints) == pytest.approx(0.22 * 10 / 40)
    assert floating(joints, threshold=0.5) == 0.0
    assert ground_penetration(joints) == 0.0


def test_jerk_of_a_cubic_trajectory_is_six_times_its_leading_coefficient():
    t = np.arange(30) / FPS
    joints = np.zeros((30, J, 3))
    joints[..., 0] = (2.0 * t**3 - t**2 + 0.5 * t)[:, None]  # x(t) in metres, t in seconds
    assert jerk(joints) == pytest.approx(12.0, rel=1e-9)
    joints[..., 0] = (4.0 * t**2)[:, None]  # constant acceleration: no jerk
    assert jerk(joints) == pytest.approx(0.0, abs=1e-6)


def test_physical_metrics_reject_bad_input():
    joints = _standing()
    nan = joints.copy()
    nan[3, 0, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        foot_skating(nan)
    with pytest.raises(ValueError, match=r"\(T, J, 3\) or \(B, T, J, 3\)"):
        ground_penetration(joints[..., :2])
    with pytest.raises(ValueError, match="at least 4 frames"):
        jerk(joints[:3])
    with pytest.raises(ValueError, match="foot_joints"):
        foot_skating(joints, foot_joints=(10, 22))
    with pytest.raises(ValueError, match="fps"):
        jerk(joints, fps=0)
    with pytest.raises(ValueError, match="height_threshold"):
        foot_skating(joints, height_threshold=-1.0)
    with pytest.raises(ValueError, match="lengths"):
        floating(np.stack([joints, joints]), lengths=[41, 42])


def test_ground_truth_clip_rests_on_the_floor():
    # HumanML3D puts each clip's lowest joint at y = 0: no penetration, and a real kick motion
    # skates in a minority of frames.
    joints = np.load(require(HUMANML3D_REF / "new_joints" / "000000.npy"))
    assert ground_penetration(joints) == 0.0
    assert joints[..., 1].min() == 0.0
    skating = foot_skating(joints)
    assert 0.0 <= skating["skate_ratio"] < 0.3 and 0.0 < skating["skate_speed"] < 0.5
    assert 0.0 < jerk(joints) < 200.0
