"""Text-to-motion metrics as pure functions: FID, R-precision, MM Dist, Diversity, MultiModality,
and the reconstruction error MPJPE.

The definitions follow the T2M protocol (Guo et al. 2022, EricGuo5513/text-to-motion
`utils/metrics.py` and `final_evaluations.py`), which MDM, MoMask and T2M-GPT reuse unchanged, so
numbers computed from T2M-evaluator embeddings are comparable with published tables. Where this
code departs from the reference it says so next to the function; none of the departures changes
a result on valid input beyond floating-point rounding.

Inputs are numpy arrays or torch tensors (copied to the CPU); everything is computed in float64.
Non-finite input raises `ValueError`: a NaN must never become a plausible-looking number.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.linalg import LinAlgWarning, sqrtm
from scipy.spatial.distance import cdist

from dcmotion.motion.skeleton import T2M

__all__ = [
    "activation_statistics",
    "diversity",
    "fid",
    "fid_from_embeddings",
    "mm_dist",
    "mpjpe",
    "multimodality",
    "per_joint_error",
    "r_precision",
    "text_motion_matching",
]

# The T2M protocol's sizes (T2M's final_evaluations.py, EricGuo5513/text-to-motion @ 72df96e).
R_PRECISION_BATCH = 32
TOP_K = 3
DIVERSITY_PAIRS = 300
MULTIMODALITY_PAIRS = 10


def as_float_array(x, name: str, ndim: int | None = None, expected: str = "") -> np.ndarray:
    """`x` (numpy, torch or nested lists) as a finite float64 array; ValueError otherwise.

    Shared by every metric in this package. `expected` names the shape in error messages.
    """
    if hasattr(x, "detach"):  # torch.Tensor, without importing torch here
        x = x.detach().cpu().double().numpy()
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected a numeric array, got {type(x).__name__}") from err
    if ndim is not None and arr.ndim != ndim:
        shape = f" {expected}" if expected else ""
        raise ValueError(f"{name}: expected a {ndim}-d array{shape}, got shape {arr.shape}")
    finite = np.isfinite(arr)
    if not finite.all():
        first = tuple(int(i) for i in np.argwhere(~finite)[0])
        raise ValueError(
            f"{name}: {int((~finite).sum())} non-finite value(s) (NaN or inf), first at index "
            f"{first}; metrics are only defined on finite input"
        )
    return arr


def _rng(seed: int | np.random.Generator | None) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


# --- FID ---------------------------------------------------------------------------------------


def activation_statistics(embeddings) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of a set of embeddings, the Gaussian that FID compares.

    Args:
        embeddings: (N, D) with N >= 2.
    Returns:
        mu (D,) and sigma (D, D), the unbiased covariance (np.cov, ddof 1), as T2M's
        `calculate_activation_statistics`.
    """
    x = as_float_array(embeddings, "embeddings", ndim=2, expected="(N, D)")
    if x.shape[0] < 2:
        raise ValueError(f"embeddings: a covariance needs at least 2 samples, got {x.shape[0]}")
    return x.mean(axis=0), np.atleast_2d(np.cov(x, rowvar=False))


def fid(mu1, sigma1, mu2, sigma2, eps: float = 1e-6) -> float:
    """Fréchet distance between the Gaussians N(mu1, sigma1) and N(mu2, sigma2).

    d² = ||mu1 - mu2||² + Tr(sigma1 + sigma2 - 2 (sigma1 sigma2)^{1/2})
    (Heusel et al. 2017, "GANs trained by a two time-scale update rule..."; the implementation is
    T2M's `calculate_frechet_distance` in utils/metrics.py, itself from pytorch-fid.)

    Args:
        mu1, mu2: (D,) means. sigma1, sigma2: (D, D) covariances, in the same embedding space.
        eps: added to both diagonals when the product is singular and its square root is not
            finite (the reference's retry, same default). As in the reference only the square
            root sees the offset, which shifts the result slightly (by -2 * D * eps for
            identity covariances).
    Returns:
        The distance in squared embedding units, as a float (>= 0 up to rounding).
    Raises:
        ValueError: for mismatched shapes, non-finite input, or when the square root has an
            imaginary component above 1e-3 on its diagonal (the covariances are then not
            positive semi-definite, e.g. estimated from too few samples).
    """
    mu1 = np.atleast_1d(as_float_array(mu1, "mu1"))
    mu2 = np.atleast_1d(as_float_array(mu2, "mu2"))
    sigma1 = np.atleast_2d(as_float_array(sigma1, "sigma1"))
    sigma2 = np.atleast_2d(as_float_array(sigma2, "sigma2"))
    dim = mu1.shape[0]
    if mu1.ndim != 1 or mu2.shape != mu1.shape:
        raise ValueError(f"mu1 {mu1.shape} and mu2 {mu2.shape}: expected two (D,) vectors")
    if sigma1.shape != (dim, dim) or sigma2.shape != (dim, dim):
        raise ValueError(
            f"sigma1 {sigma1.shape} and sigma2 {sigma2.shape}: expected ({dim}, {dim}) "
            f"covariances to match the means"
        )
    diff = mu1 - mu2
    # scipy warns when the product is singular (N <= D samples); the result is still checked
    # below, so the warning adds nothing.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LinAlgWarning)
        covmean = sqrtm(sigma1 @ sigma2)
        if not np.isfinite(covmean).all():
            warnings.warn(
                f"fid: sigma1 @ sigma2 is singular; adding {eps} to both diagonals",
                RuntimeWarning,
                stacklevel=2,
            )
            offset = np.eye(dim) * eps
            covmean = sqrtm((sigma1 + offset) @ (sigma2 + offset))
    if not np.isfinite(covmean).all():
        raise ValueError("fid: the square root of sigma1 @ sigma2 is not finite even with eps")
    if np.iscomplexobj(covmean):
        if not np.allclose(np.diagonal(covmean).imag, 0, atol=1e-3):
            raise ValueError(
                f"fid: sqrtm(sigma1 @ sigma2) has an imaginary component of "
                f"{np.abs(covmean.imag).max():.3g}; are both covariances positive semi-definite?"
            )
        covmean = covmean.real
    return float(diff @ diff + np.trace(sigma1) + np.trace(sigma2) - 2.0 * np.trace(covmean))


def fid_from_embeddings(a, b, eps: float = 1e-6) -> float:
    """FID between two sets of embeddings, a (N1, D) and b (N2, D), each with N >= 2."""
    mu1, sigma1 = activation_statistics(a)
    mu2, sigma2 = activation_statistics(b)
    if mu1.shape != mu2.shape:
        raise ValueError(f"a and b: embedding sizes differ ({mu1.shape[0]} vs {mu2.shape[0]})")
    return fid(mu1, sigma1, mu2, sigma2, eps=eps)


# --- R-precision and MM Dist -------------------------------------------------------------------


def text_motion_matching(
    text_emb, motion_emb, batch_size: int = R_PRECISION_BATCH, top_k: int = TOP_K
) -> dict:
    """R-precision and MM Dist ("Matching Score" in T2M's code) from one pass.

    Row i of `text_emb` and row i of `motion_emb` are a matched pair. The pairs are split into
    consecutive batches of `batch_size`; within a batch each text ranks the batch's motions by
    Euclidean distance, and a top-k hit means its own motion is among the k nearest. This is
    T2M's protocol, so the chance level is k / batch_size (1/32, 2/32, 3/32).

    Choices:
    - The last N mod batch_size pairs are dropped, as the reference does (its loaders use
      drop_last=True: T2M final_evaluations.py, MoMask utils/eval_t2m.py), and MM Dist is averaged
      over the same pairs.
      The reference also shuffles the test set, so pass the pairs in a random order: which pairs
      share a batch changes R-precision.
    - Distances are computed directly (scipy cdist) instead of the reference's
      sqrt(-2 t·m + |t|² + |m|²), which is the same number up to rounding but can give NaN when a
      text and a motion embedding coincide.
    - Ties in distance rank by motion index (a stable sort); the reference's argsort order for
      ties is unspecified.

    Args:
        text_emb, motion_emb: (N, D) with N >= batch_size.
        batch_size: pairs per retrieval gallery (32 in the protocol).
        top_k: largest k to report, 1 <= top_k <= batch_size.
    Returns:
        {"r_precision": (top_k,) array of top-1..top-k accuracies in [0, 1],
         "mm_dist": mean distance between matched embeddings (embedding units),
         "num_samples": pairs used, "num_dropped": pairs left out}.
    """
    text = as_float_array(text_emb, "text_emb", ndim=2, expected="(N, D)")
    motion = as_float_array(motion_emb, "motion_emb", ndim=2, expected="(N, D)")
    if text.shape != motion.shape:
        raise ValueError(
            f"text_emb {text.shape} and motion_emb {motion.shape}: expected the same (N, D), "
            f"row i of each being a matched pair"
        )
    if not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        raise ValueError(f"batch_size: expected a positive integer, got {batch_size!r}")
    if not isinstance(top_k, (int, np.integer)) or not 1 <= top_k <= batch_size:
        raise ValueError(
            f"top_k: expected an integer in [1, batch_size={batch_size}], got {top_k!r}"
        )
    num = text.shape[0]
    num_batches = num // batch_size
    if num_batches == 0:
        raise ValueError(
            f"text_emb: R-precision needs at least one full batch of {batch_size} pairs, got {num}"
        )
    hits = np.zeros(top_k, dtype=np.int64)
    distance_sum = 0.0
    ks = np.arange(1, top_k + 1)
    for start in range(0, num_batches * batch_size, batch_size):
        dist = cdist(text[start : start + batch_size], motion[start : start + batch_size])
        distance_sum += float(np.trace(dist))
        order = np.argsort(dist, axis=1, kind="stable")
        # 0-based rank of each text's own motion among the batch's motions.
        rank = np.argmax(order == np.arange(batch_size)[:, None], axis=1)
        hits += (rank[:, None] < ks[None, :]).sum(axis=0)
    used = num_batches * batch_size
    return {
        "r_precision": hits / used,
        "mm_dist": distance_sum / used,
        "num_samples": used,
        "num_dropped": num - used,
    }


def r_precision(
    text_emb, motion_emb, batch_size: int = R_PRECISION_BATCH, top_k: int = TOP_K
) -> np.ndarray:
    """(top_k,) top-1..top-k retrieval accuracies; see `text_motion_matching`."""
    return text_motion_matching(text_emb, motion_emb, batch_size, top_k)["r_precision"]


def mm_dist(text_emb, motion_emb, batch_size: int = R_PRECISION_BATCH) -> float:
    """MM Dist (T2M's "Matching Score"): mean Euclidean distance between matched text and motion
    embeddings, over the same full batches as R-precision; see `text_motion_matching`."""
    return text_motion_matching(text_emb, motion_emb, batch_size, top_k=1)["mm_dist"]


# --- Diversity and MultiModality ---------------------------------------------------------------


def diversity(
    embeddings, num_pairs: int = DIVERSITY_PAIRS, seed: int | np.random.Generator | None = None
) -> float:
    """Diversity: mean L2 distance between `num_pairs` random pairs of motion embeddings.

    T2M's `calculate_diversity`: two index sets of `num_pairs` are drawn independently, each
    without replacement, and row first[i] is paired with row second[i] (so a pair can be one
    sample with itself, as in the reference).

    Args:
        embeddings: (N, D) with N >= num_pairs. (The reference asserts N > num_pairs; N ==
            num_pairs is accepted here since drawing without replacement only needs N >= it.)
        num_pairs: 300 in the protocol (MoMask uses 100 when N <= 300).
        seed: an int or a numpy Generator for the draws; None draws fresh entropy.
    Returns:
        Mean distance in embedding units.
    """
    x = as_float_array(embeddings, "embeddings", ndim=2, expected="(N, D)")
    if not isinstance(num_pairs, (int, np.integer)) or num_pairs < 1:
        raise ValueError(f"num_pairs: expected a positive integer, got {num_pairs!r}")
    if x.shape[0] < num_pairs:
        raise ValueError(
            f"embeddings: diversity draws num_pairs={num_pairs} samples without replacement but "
            f"got only {x.shape[0]}; pass more samples or a smaller num_pairs"
        )
    rng = _rng(seed)
    first = rng.choice(x.shape[0], num_pairs, replace=False)
    second = rng.choice(x.shape[0], num_pairs, replace=False)
    return float(np.linalg.norm(x[first] - x[second], axis=1).mean())


def multimodality(
    embeddings,
    num_pairs: int = MULTIMODALITY_PAIRS,
    seed: int | np.random.Generator | None = None,
) -> float:
    """MultiModality: mean L2 distance between motions generated from the same prompt.

    T2M's `calculate_multimodality`: two sets of `num_pairs` repeat indices are drawn
    independently without replacement, shared by every prompt, and repeat first[i] of each
    prompt is paired with repeat second[i] of the same prompt (a pair may be one repeat with
    itself, as in the reference). The mean is over prompts x pairs.

    Args:
        embeddings: (num_prompts, num_repeats, D) with num_repeats >= max(2, num_pairs); the
            protocol uses (100, 30, 512). (The reference asserts num_repeats > num_pairs.)
        num_pairs: 10 in the protocol.
        seed: an int or a numpy Generator; None draws fresh entropy.
    Returns:
        Mean distance in embedding units.
    """
    x = as_float_array(embeddings, "embeddings", ndim=3, expected="(num_prompts, num_repeats, D)")
    if not isinstance(num_pairs, (int, np.integer)) or num_pairs < 1:
        raise ValueError(f"num_pairs: expected a positive integer, got {num_pairs!r}")
    num_prompts, num_repeats, _ = x.shape
    if num_prompts < 1:
        raise ValueError(f"embeddings: expected at least one prompt, got shape {x.shape}")
    if num_repeats < 2:
        raise ValueError(
            f"embeddings: multimodality compares repeats of one prompt and needs num_repeats >= 2, "
            f"got shape {x.shape}"
        )
    if num_repeats < num_pairs:
        raise ValueError(
            f"embeddings: multimodality draws num_pairs={num_pairs} repeats without replacement "
            f"but got only num_repeats={num_repeats}"
        )
    rng = _rng(seed)
    first = rng.choice(num_repeats, num_pairs, replace=False)
    second = rng.choice(num_repeats, num_pairs, replace=False)
    return float(np.linalg.norm(x[:, first] - x[:, second], axis=2).mean())


# --- Reconstruction ----------------------------------------------------------------------------


def _joint_errors(pred_joints, true_joints, mask, align_root: bool, root: int):
    """Per-joint L2 errors (N, J) in metres over the valid frames, flattened over batch x time."""
    pred = as_float_array(pred_joints, "pred_joints")
    true = as_float_array(true_joints, "true_joints")
    if pred.ndim not in (3, 4) or pred.shape[-1] != 3:
        raise ValueError(f"pred_joints: expected (B, T, J, 3) or (T, J, 3), got {pred.shape}")
    if true.shape != pred.shape:
        raise ValueError(f"pred_joints {pred.shape} and true_joints {true.shape}: shapes differ")
    if not 0 <= root < pred.shape[-2]:
        raise ValueError(f"root: joint index {root} is out of range for {pred.shape[-2]} joints")
    if align_root:
        pred = pred - pred[..., root : root + 1, :]
        true = true - true[..., root : root + 1, :]
    err = np.linalg.norm(pred - true, axis=-1)  # (..., T, J)
    if mask is None:
        return err.reshape(-1, err.shape[-1])
    if hasattr(mask, "detach"):
        mask = mask.detach().cpu().numpy()
    valid = np.asarray(mask)
    if valid.shape != err.shape[:-1]:
        raise ValueError(
            f"mask: expected shape {err.shape[:-1]} (frames of the joints), got {valid.shape}"
        )
    if valid.dtype != bool:
        if not np.isin(valid, (0, 1)).all():
            raise ValueError("mask: expected booleans or 0/1 values (1 = valid frame)")
        valid = valid.astype(bool)
    if not valid.any():
        raise ValueError("mask: no valid frame; the error is undefined")
    return err[valid]


def mpjpe(
    pred_joints, true_joints, mask=None, align_root: bool = True, root: int = T2M.root
) -> float:
    """Mean per-joint position error in millimetres, frame-weighted over valid frames.

    Follows MoMask's `calculate_mpjpe` / `evaluation_vqvae_plus_mpjpe` (EricGuo5513/momask-codes @
    94a6636, utils/eval_t2m.py): both skeletons are translated so that their root joint is at the
    origin in every frame, the per-joint L2 distance is averaged over joints, then over all valid
    frames of all clips (a long clip weighs more than a short one). MoMask's code reports metres;
    this returns millimetres.

    Args:
        pred_joints, true_joints: (B, T, J, 3) or (T, J, 3) positions in metres (KIT-ML joints
            must first be scaled to metres with `KIT.unit_scale`).
        mask: optional (B, T) or (T,) booleans, True for frames inside each clip's length.
        align_root: subtract each pose's root position first (True in the reference). False gives
            the global-position error, which also counts trajectory drift.
        root: the root joint index (the skeleton's root, 0 for t2m and kit).
    Returns:
        MPJPE in mm.
    """
    return float(_joint_errors(pred_joints, true_joints, mask, align_root, root).mean() * 1000.0)


def mpjpe_sum(
    pred_joints, true_joints, mask=None, align_root: bool = True, root: int = T2M.root
) -> tuple[float, int]:
    """(sum over the valid frames of each frame's mean per-joint error, in the joints' units;
    the number of valid frames), the two parts of `mpjpe`, for averaging over many batches:
    MPJPE = sum of the sums / sum of the frames (x 1000 for mm from metres). Arguments as in
    `mpjpe`."""
    err = _joint_errors(pred_joints, true_joints, mask, align_root, root)  # (frames, J)
    return float(err.mean(-1).sum()), int(err.shape[0])


def per_joint_error(
    pred_joints, true_joints, mask=None, align_root: bool = True, root: int = T2M.root
) -> np.ndarray:
    """(J,) mean position error of each joint in millimetres over the valid frames.

    Same arguments and alignment as `mpjpe`, whose value is the mean of this vector. With
    align_root the root's own error is 0 by construction.
    """
    return _joint_errors(pred_joints, true_joints, mask, align_root, root).mean(axis=0) * 1000.0
