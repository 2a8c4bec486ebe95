"""The T2M text-motion evaluator (Guo et al. 2022), the model behind FID and R-precision.

The field's HumanML3D / KIT-ML FID, R-precision, matching-score, diversity and multimodality
numbers embed texts and motions with one released checkpoint per dataset, T2M's
`text_mot_match/model/finest.tar`. The modules here have the structure and
parameter names of T2M's `networks/modules.py`, so its state dicts load with `strict=True`:

    text:   word vectors (B, 22, 300) + POS one-hots (B, 22, 15)
            -> TextEncoderBiGRUCo (bi-GRU 512)                            -> (B, 512)
    motion: normalised features (B, T, F) without the 4 foot contacts (B, T, F - 4)
            -> MovementConvEncoder (two stride-2 convs: one code per 4 frames) (B, T / 4, 512)
            -> MotionEncoderBiGRUCo (bi-GRU 1024, reads length // 4 codes)    -> (B, 512)

F is 263 for HumanML3D ("t2m") and 251 for KIT-ML ("kit"). The movement encoder was pre-trained
as a convolutional autoencoder with `MovementConvDecoder` (codes -> all F features) and frozen;
the two GRU encoders were then trained contrastively (T2M train_tex_mot_match.py).

    evaluator = load_official_evaluator("checkpoints/t2m")
    motion = evaluator.normalizer.normalize(features)        # raw (B, T, 263) -> evaluator units
    m = evaluator.embed_motion(motion, lengths)              # (B, 512)
    t = evaluator.embed_text(*process_caption_batch(tokens, GloveVectorizer("glove")))

Expected folder layout (what T2M's and MoMask's evaluator zips unpack to):

    checkpoints/                          <- `folder` may be this (then `dataset` picks t2m/kit)
      t2m/                                <- ... or this
        text_mot_match/model/finest.tar   the evaluator (required)
        Comp_v6_KLD01/meta/mean.npy       the statistics it was trained and is run with (T2M's
        Comp_v6_KLD01/meta/std.npy          name; MoMask ships them as Comp_v6_KLD005/meta)
      kit/
        text_mot_match/model/finest.tar
        Comp_v6_KLD005/meta/{mean,std}.npy

`finest.tar` is a `torch.save` dict with the state dicts under 'text_encoder', 'motion_encoder'
and 'movement_encoder' (plus the Adam states 'opt_text_encoder', 'opt_motion_encoder', 'epoch'
and 'iter', which are not used). The meta statistics are not HumanML3D's Mean.npy / Std.npy: the
std of the root and foot-contact groups is about 1/25 of it (docs/representation.md), so always
normalise with the evaluator's own files. Without them `evaluator.normalizer` is None.

Batch order. T2M packs the GRU inputs with `pack_padded_sequence`'s default
`enforce_sorted=True`, so lengths must be descending: its collate_fn sorts a batch by caption
length, and `get_co_embeddings` sorts the motions by length and reorders the text embeddings
the same way, returning both in that sorted order ("not following the order of inputs"). Here
packing uses `enforce_sorted=False`, which sorts and restores the order inside PyTorch, so both
methods take any order and row i of each output belongs to input i. The protocol's metrics
only need text i and motion i to stay paired, so they agree (except for which random pairs
diversity happens to draw).

Padding. The convolutions' receptive field reaches 3 frames past a length that is a multiple
of 4, so T2M's embedding depends on what follows the motion; its loaders always zero-pad (after
normalisation). `embed_motion` zeroes every frame at or after `lengths` itself, so the embedding
depends only on the first `length` frames and equals T2M's on zero-padded input.
"""

from __future__ import annotations

import os
import pickle
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn
from torch.nn.utils.rnn import pack_padded_sequence

from dcmotion.data.dataset import UNIT_LENGTH
from dcmotion.evaluation.words import MAX_TEXT_LEN, POS_ENUMERATOR
from dcmotion.io.files import MotionFileError, load_npy
from dcmotion.motion.layout import feature_layout
from dcmotion.motion.normalizer import Normalizer

__all__ = [
    "EvaluatorConfig",
    "Evaluator",
    "MovementConvEncoder",
    "MovementConvDecoder",
    "TextEncoderBiGRUCo",
    "MotionEncoderBiGRUCo",
    "EvaluatorCheckpointError",
    "load_official_evaluator",
    "CHECKPOINT_PARTS",
    "CHECKPOINT_FILE",
    "STATS_FOLDERS",
]

#: Where the evaluator lies inside `checkpoints/<dataset>/`.
CHECKPOINT_FILE = Path("text_mot_match", "model", "finest.tar")
#: finest.tar key -> `Evaluator` attribute (the same names).
CHECKPOINT_PARTS = ("text_encoder", "motion_encoder", "movement_encoder")
#: Folders holding the evaluator's mean.npy / std.npy, tried in order: T2M's, then MoMask's.
STATS_FOLDERS = {
    "t2m": (Path("Comp_v6_KLD01", "meta"), Path("Comp_v6_KLD005", "meta")),
    "kit": (Path("Comp_v6_KLD005", "meta"),),
}


class EvaluatorCheckpointError(ValueError):
    """An evaluator checkpoint or statistics file that cannot be used; names the file."""


def _init_weight(module: nn.Module) -> None:
    # T2M's init: Xavier-normal weights and zero biases for convs and linears; GRUs keep
    # PyTorch's default. Only matters when training an evaluator from scratch.
    if isinstance(module, (nn.Conv1d, nn.ConvTranspose1d, nn.Linear)):
        nn.init.xavier_normal_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)


_T2M_NO_CONTACT = feature_layout("t2m")["no_contact"].stop  # 259
_T2M_DIM = feature_layout("t2m").dim  # 263


class MovementConvEncoder(nn.Module):
    """Motion features -> one 'movement' code per 4 frames.

    forward: (B, T, input_size) -> (B, T // 4, output_size). Each conv (kernel 4, stride 2,
    padding 1) maps a length t to floor(t / 2). In the evaluator the input is the normalised
    features without the foot contacts (F - 4 = 259 for t2m, 247 for kit).
    """

    def __init__(
        self, input_size: int = _T2M_NO_CONTACT, hidden_size: int = 512, output_size: int = 512
    ) -> None:
        super().__init__()
        self.main = nn.Sequential(
            nn.Conv1d(input_size, hidden_size, 4, 2, 1),
            nn.Dropout(0.2, inplace=True),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Conv1d(hidden_size, output_size, 4, 2, 1),
            nn.Dropout(0.2, inplace=True),
            nn.LeakyReLU(0.2, inplace=True),
        )
        self.out_net = nn.Linear(output_size, output_size)
        self.apply(_init_weight)

    def forward(self, inputs: Tensor) -> Tensor:
        outputs = self.main(inputs.transpose(1, 2)).transpose(1, 2)
        return self.out_net(outputs)


class MovementConvDecoder(nn.Module):
    """Movement codes -> motion features, for pre-training the movement encoder as an autoencoder.

    forward: (B, T', input_size) -> (B, 4 T', output_size). T2M decodes all F features (263 for
    t2m, foot contacts included) from codes of the features without contacts.
    """

    def __init__(
        self, input_size: int = 512, hidden_size: int = 512, output_size: int = _T2M_DIM
    ) -> None:
        super().__init__()
        self.main = nn.Sequential(
            nn.ConvTranspose1d(input_size, hidden_size, 4, 2, 1),
            nn.LeakyReLU(0.2, inplace=True),
            nn.ConvTranspose1d(hidden_size, output_size, 4, 2, 1),
            nn.LeakyReLU(0.2, inplace=True),
        )
        self.out_net = nn.Linear(output_size, output_size)
        self.apply(_init_weight)

    def forward(self, inputs: Tensor) -> Tensor:
        outputs = self.main(inputs.transpose(1, 2)).transpose(1, 2)
        return self.out_net(outputs)


def _last_states(gru: nn.GRU, hidden: Tensor, inputs: Tensor, lengths: Tensor) -> Tensor:
    """(B, L, H) padded inputs + (B,) lengths -> (B, 2H) final forward ++ backward states.

    Packing makes the GRU stop at each length (the backward direction starts at the last real
    step), so padded steps never matter; enforce_sorted=False accepts any batch order.
    """
    packed = pack_padded_sequence(
        inputs, lengths.to("cpu", torch.int64), batch_first=True, enforce_sorted=False
    )
    _, last = gru(packed, hidden.expand(-1, inputs.shape[0], -1).contiguous())
    return torch.cat([last[0], last[1]], dim=-1)


class TextEncoderBiGRUCo(nn.Module):
    """Word vectors + POS one-hots -> a text embedding in the shared text-motion space.

    The POS one-hot is mapped to a word-sized vector and added to the word vector; a
    bidirectional GRU with a learnt initial state (`hidden`, (2, 1, hidden_size)) reads the
    first `cap_lens` rows; its final states go through an MLP.

    forward: word_embs (B, L, word_size), pos_onehot (B, L, pos_size), cap_lens (B,) int in
    any order (1 <= cap_lens <= L) -> (B, output_size), rows in input order.
    """

    def __init__(
        self,
        word_size: int = 300,
        pos_size: int = len(POS_ENUMERATOR),
        hidden_size: int = 512,
        output_size: int = 512,
    ) -> None:
        super().__init__()
        self.pos_emb = nn.Linear(pos_size, word_size)
        self.input_emb = nn.Linear(word_size, hidden_size)
        self.gru = nn.GRU(hidden_size, hidden_size, batch_first=True, bidirectional=True)
        self.output_net = nn.Sequential(
            nn.Linear(hidden_size * 2, hidden_size),
            nn.LayerNorm(hidden_size),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Linear(hidden_size, output_size),
        )
        # T2M's order of initialisation, so a seed gives T2M's initial weights
        for module in (self.input_emb, self.pos_emb, self.output_net):
            module.apply(_init_weight)
        self.hidden = nn.Parameter(torch.randn(2, 1, hidden_size))

    def forward(self, word_embs: Tensor, pos_onehot: Tensor, cap_lens: Tensor) -> Tensor:
        inputs = self.input_emb(word_embs + self.pos_emb(pos_onehot))
        return self.output_net(_last_states(self.gru, self.hidden, inputs, cap_lens))


class MotionEncoderBiGRUCo(nn.Module):
    """Movement codes -> a motion embedding in the shared text-motion space.

    forward: movements (B, T', input_size), m_lens (B,) int lengths *in codes* (frames // 4),
    any order (1 <= m_lens <= T') -> (B, output_size), rows in input order.
    """

    def __init__(
        self, input_size: int = 512, hidden_size: int = 1024, output_size: int = 512
    ) -> None:
        super().__init__()
        self.input_emb = nn.Linear(input_size, hidden_size)
        self.gru = nn.GRU(hidden_size, hidden_size, batch_first=True, bidirectional=True)
        self.output_net = nn.Sequential(
            nn.Linear(hidden_size * 2, hidden_size),
            nn.LayerNorm(hidden_size),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Linear(hidden_size, output_size),
        )
        self.apply(_init_weight)
        self.hidden = nn.Parameter(torch.randn(2, 1, hidden_size))

    def forward(self, inputs: Tensor, m_lens: Tensor) -> Tensor:
        return self.output_net(_last_states(self.gru, self.hidden, self.input_emb(inputs), m_lens))


@dataclass(frozen=True)
class EvaluatorConfig:
    """Sizes of the evaluator; the defaults are the released HumanML3D evaluator's.

    Field names are T2M's option names. `dataset` fixes the feature layout (`dim_pose` 263 for
    "t2m", 251 for "kit"); `dim_word` = 384 builds an evaluator for `MiniLMVectorizer` vectors.
    """

    dataset: str = "t2m"
    dim_word: int = 300
    dim_pos_ohot: int = len(POS_ENUMERATOR)
    dim_text_hidden: int = 512
    dim_coemb_hidden: int = 512  # size of both embeddings
    dim_motion_hidden: int = 1024
    dim_movement_enc_hidden: int = 512
    dim_movement_dec_hidden: int = 512
    dim_movement_latent: int = 512
    max_text_len: int = MAX_TEXT_LEN  # caption tokens read (+ sos, eos)
    max_motion_length: int = 196  # frames a loader pads motions to

    def __post_init__(self) -> None:
        feature_layout(self.dataset)  # ValueError naming the known datasets
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name != "dataset" and (not isinstance(value, int) or value <= 0):
                raise ValueError(f"EvaluatorConfig.{f.name} must be a positive int, got {value!r}")

    @property
    def dim_pose(self) -> int:
        """F, the size of a feature row (263 / 251)."""
        return feature_layout(self.dataset).dim

    @property
    def dim_movement_input(self) -> int:
        """F - 4: the features the movement encoder reads (all but the foot contacts)."""
        return feature_layout(self.dataset)["no_contact"].stop


def _as_lengths(lengths: Tensor | Sequence[int], batch: int, name: str) -> Tensor:
    lengths = torch.as_tensor(lengths)
    if lengths.shape != (batch,) or lengths.is_floating_point():
        raise ValueError(
            f"{name} must be ({batch},) integers, got {tuple(lengths.shape)} {lengths.dtype}"
        )
    return lengths.to(torch.int64)


class Evaluator(nn.Module):
    """The three evaluator parts, with T2M's attribute names, and the two embedding functions.

    Both `embed_*` are ordinary differentiable forwards that return rows in input order; for
    evaluation call them under `torch.no_grad()` on an evaluator in eval mode (as
    `load_official_evaluator` returns it: dropout in the movement encoder is active in train
    mode).

    Attributes:
        config: the sizes.
        normalizer: the evaluator's feature statistics (`meta/mean.npy`, `std.npy`), or None.
        source: where the weights came from ({} for a freshly initialised evaluator).
    """

    def __init__(
        self, config: EvaluatorConfig | None = None, normalizer: Normalizer | None = None
    ) -> None:
        super().__init__()
        self.config = config = config or EvaluatorConfig()
        self.normalizer = normalizer
        self.source: dict[str, Any] = {}
        self.text_encoder = TextEncoderBiGRUCo(
            config.dim_word, config.dim_pos_ohot, config.dim_text_hidden, config.dim_coemb_hidden
        )
        self.motion_encoder = MotionEncoderBiGRUCo(
            config.dim_movement_latent, config.dim_motion_hidden, config.dim_coemb_hidden
        )
        self.movement_encoder = MovementConvEncoder(
            config.dim_movement_input, config.dim_movement_enc_hidden, config.dim_movement_latent
        )

    def embed_text(
        self, word_embs: Tensor, pos_onehot: Tensor, cap_lens: Tensor | Sequence[int]
    ) -> Tensor:
        """(B, L, dim_word) word vectors, (B, L, 15) POS one-hots, (B,) lengths -> (B, 512).

        Rows at or after `cap_lens[i]` are not read. Any batch order (see the module docstring).
        """
        c = self.config
        if word_embs.ndim != 3 or word_embs.shape[-1] != c.dim_word:
            raise ValueError(
                f"word_embs must be (B, L, {c.dim_word}), got {tuple(word_embs.shape)}"
            )
        if pos_onehot.shape != (*word_embs.shape[:2], c.dim_pos_ohot):
            raise ValueError(
                f"pos_onehot must be {(*word_embs.shape[:2], c.dim_pos_ohot)} to match word_embs, "
                f"got {tuple(pos_onehot.shape)}"
            )
        batch, max_len = word_embs.shape[:2]
        cap_lens = _as_lengths(cap_lens, batch, "cap_lens")
        if batch and not (1 <= int(cap_lens.min()) and int(cap_lens.max()) <= max_len):
            raise ValueError(f"cap_lens must lie in [1, {max_len}], got {cap_lens.tolist()}")
        dtype = self.text_encoder.hidden.dtype
        return self.text_encoder(word_embs.to(dtype), pos_onehot.to(dtype), cap_lens)

    def embed_motion(self, motion: Tensor, lengths: Tensor | Sequence[int]) -> Tensor:
        """(B, T, F) normalised features (evaluator statistics), (B,) lengths in frames -> (B, 512).

        Frames at or after `lengths[i]` are zeroed first (the reference loaders' zero padding),
        so they do not change the embedding. The GRU reads `lengths // 4` movement codes, so a
        length needs at least 4 frames; the last `length % 4` frames are seen only through the
        convolutions (the reference crops lengths to multiples of 4).
        """
        c = self.config
        if motion.ndim != 3 or motion.shape[-1] != c.dim_pose:
            raise ValueError(
                f"motion must be (B, T, {c.dim_pose}) features of {c.dataset!r}, got "
                f"{tuple(motion.shape)}"
            )
        batch, frames = motion.shape[:2]
        lengths = _as_lengths(lengths, batch, "lengths")
        if batch and not (UNIT_LENGTH <= int(lengths.min()) and int(lengths.max()) <= frames):
            raise ValueError(
                f"lengths must lie in [{UNIT_LENGTH}, {frames}] frames (the GRU reads one code "
                f"per {UNIT_LENGTH} frames), got {lengths.tolist()}"
            )
        valid = torch.arange(frames, device=motion.device) < lengths.to(motion.device)[:, None]
        motion = torch.where(valid[..., None], motion, 0.0).to(self.motion_encoder.hidden.dtype)
        movements = self.movement_encoder(motion[..., : c.dim_movement_input])  # (B, T // 4, 512)
        return self.motion_encoder(movements, lengths // UNIT_LENGTH)


# -- loading the released checkpoint ----------------------------------------------------------


def _find_checkpoint(folder: Path, dataset: str) -> Path:
    tried = [folder / CHECKPOINT_FILE, folder / dataset / CHECKPOINT_FILE]
    for path in tried:
        if path.is_file():
            return path
    raise FileNotFoundError(
        f"no evaluator checkpoint under {folder}: tried {', '.join(map(str, tried))}; expected "
        f"T2M's layout checkpoints/{dataset}/{CHECKPOINT_FILE}"
    )


def _torch_load(path: Path, allow_pickle: bool) -> Any:
    with open(path, "rb") as fh:
        head = fh.read(4)
    # torch.save writes a zip archive (torch >= 1.6) or, in the legacy format, a pickle stream
    if not (head == b"PK\x03\x04" or head[:1] == b"\x80"):
        raise EvaluatorCheckpointError(
            f"{path}: not a torch checkpoint (neither a zip archive nor a pickle stream)"
        )
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # torch names the offending object on a line of its own
        reason = [ln.strip() for ln in str(exc).splitlines() if "WeightsUnpickler error" in ln]
        if not reason:
            raise EvaluatorCheckpointError(
                f"{path}: not a readable torch checkpoint ({exc})"
            ) from None
        if not allow_pickle:
            raise EvaluatorCheckpointError(
                f"{path}: holds objects other than tensors and plain containers, which "
                f"torch.load(weights_only=True) refuses ({reason[0]}). If you trust this file, "
                "load it with allow_pickle=True (that runs arbitrary pickle code)"
            ) from None
    except Exception as exc:  # truncated file: RuntimeError, EOFError, ...
        raise EvaluatorCheckpointError(
            f"{path}: not a readable torch checkpoint ({type(exc).__name__}: {exc})"
        ) from None
    warnings.warn(
        f"{path}: loading with weights_only=False (allow_pickle=True)", UserWarning, stacklevel=3
    )
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise EvaluatorCheckpointError(
            f"{path}: not a readable torch checkpoint ({type(exc).__name__}: {exc})"
        ) from None


def _state_problems(name: str, module: nn.Module, state: Any) -> list[str]:
    if not isinstance(state, dict):
        return [f"'{name}' is a {type(state).__name__}, expected a state dict"]
    expected = module.state_dict()
    problems = [f"missing {name}.{k}" for k in expected if k not in state]
    problems += [f"unexpected {name}.{k}" for k in state if k not in expected]
    for key, value in expected.items():
        got = state.get(key)
        if key in state and not isinstance(got, Tensor):
            problems.append(f"{name}.{key} is a {type(got).__name__}, expected a tensor")
        elif key in state and got.shape != value.shape:
            problems.append(
                f"{name}.{key} has shape {tuple(got.shape)}, the model {tuple(value.shape)}"
            )
    return problems


def _find_stats(folder: Path, dataset: str) -> Path | None:
    """The first of `STATS_FOLDERS[dataset]`, under `folder` or `folder/dataset`, that exists."""
    for base in (folder, folder / dataset):
        for sub in STATS_FOLDERS[dataset]:
            if (base / sub / "mean.npy").exists() or (base / sub / "std.npy").exists():
                return base / sub
    return None


def _load_stats(stats_folder: Path, dataset: str) -> Normalizer:
    try:
        mean = load_npy(stats_folder / "mean.npy", ndim=1)
        std = load_npy(stats_folder / "std.npy", ndim=1)
        # the meta std already carries T2M's feat_bias: use it as it is
        return Normalizer(mean=mean, std=std, skeleton=dataset, feat_bias=1.0)
    except (MotionFileError, ValueError) as exc:
        raise EvaluatorCheckpointError(f"evaluator statistics in {stats_folder}: {exc}") from None


def load_official_evaluator(
    folder: str | os.PathLike,
    dataset: str = "t2m",
    *,
    config: EvaluatorConfig | None = None,
    stats_folder: str | os.PathLike | None = None,
    device: str | torch.device = "cpu",
    allow_pickle: bool = False,
) -> Evaluator:
    """Load T2M's released evaluator (layout: the module docstring), frozen and in eval mode.

    Args:
        folder: `checkpoints/<dataset>` or its parent `checkpoints`.
        dataset: "t2m" (HumanML3D, 263-d features) or "kit" (KIT-ML, 251-d).
        config: other sizes (default: the released ones for `dataset`); must have `dataset`.
        stats_folder: a folder with the evaluator's mean.npy / std.npy; default: the first of
            `STATS_FOLDERS[dataset]` that exists (none: `normalizer` is None).
        device: where to put the weights.
        allow_pickle: accept a checkpoint that `torch.load(weights_only=True)` refuses, by
            unpickling it in full. Only for files you trust.

    Raises:
        FileNotFoundError: no finest.tar in the layout (names the paths tried).
        EvaluatorCheckpointError: an unreadable file, missing top-level keys, or state dicts
            whose keys or shapes differ from the model (all listed, with the file).
    """
    config = config or EvaluatorConfig(dataset=dataset)
    if config.dataset != dataset:
        raise ValueError(f"config.dataset is {config.dataset!r} but dataset is {dataset!r}")
    folder = Path(folder)
    path = _find_checkpoint(folder, dataset)
    checkpoint = _torch_load(path, allow_pickle)
    if not isinstance(checkpoint, dict):
        raise EvaluatorCheckpointError(
            f"{path}: holds a {type(checkpoint).__name__}, expected a dict with keys "
            f"{list(CHECKPOINT_PARTS)}"
        )
    absent = [k for k in CHECKPOINT_PARTS if k not in checkpoint]
    if absent:
        raise EvaluatorCheckpointError(
            f"{path}: missing keys {absent}; found {sorted(map(str, checkpoint))}, expected "
            f"{list(CHECKPOINT_PARTS)} (T2M TextMotionMatchTrainer.save)"
        )
    evaluator = Evaluator(config)
    problems = []
    for name in CHECKPOINT_PARTS:
        problems += _state_problems(name, getattr(evaluator, name), checkpoint[name])
    if problems:
        raise EvaluatorCheckpointError(
            f"{path}: does not match the {dataset!r} evaluator with {config}:\n  "
            + "\n  ".join(problems)
        )
    for name in CHECKPOINT_PARTS:
        getattr(evaluator, name).load_state_dict(checkpoint[name], strict=True)
    stats = Path(stats_folder) if stats_folder is not None else _find_stats(folder, dataset)
    evaluator.normalizer = None if stats is None else _load_stats(stats, dataset)
    epoch = checkpoint.get("epoch")
    evaluator.source = {
        "checkpoint": str(path),
        "epoch": int(epoch) if isinstance(epoch, (int, Tensor)) else None,
        "stats": None if stats is None else str(stats),
    }
    return evaluator.to(device).eval().requires_grad_(False)
