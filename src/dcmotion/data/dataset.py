"""The standard T2M text-motion Dataset, the window Dataset for tokenizer training, and `collate`.

`Text2MotionDataset` follows the protocol of the T2M / MoMask loaders (Text2MotionDatasetV2,
MoMask Text2MotionDatasetEval), which every HumanML3D / KIT-ML number in the literature uses:

construction (once)
    * a clip is kept iff `min_motion_len <= T < max_motion_len` (40 / 24 frames for t2m / kit,
      200); a clip outside these bounds is dropped with all its sub-clips;
    * a caption with start/end 0/0 describes the whole clip; the whole-clip entry exists only if
      at least one caption is 0/0, and holds all of them;
    * any other caption makes its own entry, the sub-clip
      `features[int(start * fps_factor) : int(end * fps_factor)]` (fps_factor 20 for both
      datasets, as in the reference; KIT captions are always 0/0), filtered by the same bounds;
    * entries are sorted by length (stable, so ties keep split-file order with a clip's
      sub-clips before its whole-clip entry), like the reference.

per item (random, drawn from the dataset's own `torch.Generator`)
    1. one of the entry's captions, uniformly;
    2. the crop length m: `(L // unit_length) * unit_length` ('single', p = 2/3) or one unit
       less ('double', p = 1/3), the reference's `coin2`;
    3. a start uniform in `[0, L - m]`;
    4. normalise with the `Normalizer`, then zero-pad (after normalisation) to
       `max_motion_length` = 196 rows.

What the reference adds for its evaluator (GloVe word vectors, sos/eos padding of the tokens to
22) belongs to the evaluator, which reads `MotionItem.tokens`.

`MotionWindowDataset` is the tokenizer-training loader (MotionDataset / T2M-GPT VQMotionDataset):
a fixed-size window at a random start from every clip at least that long. It is a second small
class rather than a mode because it shares none of the protocol above: no captions, no
sub-clips, no length bounds, no padding.

Usage:

    ds = Text2MotionDataset("data/HumanML3D", "train", seed=0)
    loader = DataLoader(ds, batch_size=32, shuffle=True, drop_last=True, collate_fn=collate,
                        generator=torch.Generator().manual_seed(0))

Randomness: with `seed` fixed, the items drawn in a given order are reproducible. In DataLoader
workers each worker reseeds from (`seed`, the worker's seed), which the DataLoader derives from
its `generator`, so a seeded loader is reproducible too and workers do not repeat each other.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset, get_worker_info

from dcmotion.data.captions import Caption
from dcmotion.data.folder import BadClip, Clip, HumanML3DFolder, OnError
from dcmotion.motion.normalizer import Normalizer

__all__ = [
    "Text2MotionDataset",
    "MotionWindowDataset",
    "MotionItem",
    "TrainingBatch",
    "Entry",
    "collate",
    "build_entries",
    "MIN_MOTION_LEN",
    "MAX_MOTION_LEN",
    "MAX_MOTION_LENGTH",
    "UNIT_LENGTH",
    "FPS_FACTOR",
    "WINDOW_SIZE",
    "repeat_factors",
]

#: Shortest clip kept, in feature frames (T2M get_opt / MoMask: 40 for HumanML3D, 24 for KIT).
MIN_MOTION_LEN = {"t2m": 40, "kit": 24}
#: Clips of this many frames or more are dropped (exclusive bound; raw clips are < 200 frames).
MAX_MOTION_LEN = 200
#: Padded length of an item: the largest multiple of 4 that a 199-row clip can be cropped to.
MAX_MOTION_LENGTH = 196
#: Crop lengths are multiples of this (the tokenizers downsample time by 4).
UNIT_LENGTH = 4
#: Seconds -> frames for caption start/end (HumanML3D's 20 fps, used for KIT too).
FPS_FACTOR = 20.0
#: Window of the tokenizer-training loader (T2M-GPT / MoMask `window_size`).
WINDOW_SIZE = 64
#: The reference varies the crop length ('double') only for units shorter than this.
_COIN_MAX_UNIT = 10


# -- items and batches ------------------------------------------------------------------------
@dataclass
class MotionItem:
    """One training / evaluation example.

    Attributes:
        motion: (L, F) float32 normalised features, zero after `length` rows (L = padded length).
        length: number of valid rows (frames at 20 fps for t2m, 12.5 for kit).
        mask: (L,) bool, True on the `length` valid rows.
        caption: the sampled caption ("" for window items).
        tokens: its "word/POS" tokens ([] for window items).
        name: the entry name (clip name, or `clip[a:b]` for a sub-clip of frames a..b-1).
    """

    motion: torch.Tensor
    length: int
    mask: torch.Tensor
    caption: str
    tokens: list[str]
    name: str


@dataclass
class TrainingBatch:
    """A batch from `collate`.

    Attributes:
        motion: (B, L, F) float32, zero-padded. lengths: (B,) int64. mask: (B, L) bool.
        captions, tokens, names: per item, in batch order.
    """

    motion: torch.Tensor
    lengths: torch.Tensor
    mask: torch.Tensor
    captions: list[str]
    tokens: list[list[str]]
    names: list[str]

    def __len__(self) -> int:
        return int(self.motion.shape[0])

    def to(self, device: torch.device | str, non_blocking: bool = False) -> TrainingBatch:
        return TrainingBatch(
            motion=self.motion.to(device, non_blocking=non_blocking),
            lengths=self.lengths.to(device, non_blocking=non_blocking),
            mask=self.mask.to(device, non_blocking=non_blocking),
            captions=self.captions,
            tokens=self.tokens,
            names=self.names,
        )

    def pin_memory(self) -> TrainingBatch:
        """Called by DataLoader(pin_memory=True)."""
        return TrainingBatch(
            self.motion.pin_memory(),
            self.lengths.pin_memory(),
            self.mask.pin_memory(),
            self.captions,
            self.tokens,
            self.names,
        )


def collate(items: Sequence[MotionItem], trim: bool = False) -> TrainingBatch:
    """Stack items into a `TrainingBatch` (use as `DataLoader(collate_fn=collate)`).

    Args:
        items: items of the same feature size F; their padded lengths may differ.
        trim: cut the padding to the longest `length` in the batch (L = max length) instead
            of keeping the items' padded length (L = the longest item tensor, 196 by default).
            Use `functools.partial(collate, trim=True)` as a `collate_fn`.
    """
    if not items:
        raise ValueError("collate: expected at least one item")
    lengths = torch.tensor([it.length for it in items], dtype=torch.int64)
    width = int(lengths.max()) if trim else max(int(it.motion.shape[0]) for it in items)
    feat = int(items[0].motion.shape[-1])
    motion = torch.zeros(len(items), width, feat, dtype=torch.float32)
    for i, it in enumerate(items):
        if it.motion.shape[-1] != feat:
            raise ValueError(
                f"collate: item {i} has {it.motion.shape[-1]} features, expected {feat}"
            )
        n = min(width, it.length)
        motion[i, :n] = it.motion[:n]
    mask = torch.arange(width)[None, :] < lengths[:, None]
    return TrainingBatch(
        motion=motion,
        lengths=lengths,
        mask=mask,
        captions=[it.caption for it in items],
        tokens=[list(it.tokens) for it in items],
        names=[it.name for it in items],
    )


# -- entries ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Entry:
    """One dataset entry: a whole clip, or the sub-clip of one caption.

    Attributes:
        name: `clip` for the whole clip, `clip[a:b]` for a sub-clip (a `~k` suffix keeps names
            unique when two captions give the same frames).
        clip: the source clip name.
        frames: (a, b), the entry covers source frames a..b-1.
        features: (b - a, F) raw features (a view into the clip's array).
        captions: the captions an item draws from.
    """

    name: str
    clip: str
    frames: tuple[int, int]
    features: np.ndarray
    captions: tuple[Caption, ...]

    @property
    def length(self) -> int:
        return int(self.features.shape[0])


def repeat_factors(labels: Sequence[str], threshold: float) -> np.ndarray:
    """How many times each entry is listed under repeat-factor sampling.

    LVIS's rule (Gupta, Dollar and Girshick, "LVIS: A Dataset for Large Vocabulary Instance
    Segmentation", CVPR 2019, Sec. 4.2): a label c that a fraction f_c of the entries carry gets
    r_c = max(1, sqrt(threshold / f_c)); here r_c is rounded to the nearest integer (at least 1)
    and the entry listed r_c times, so labels rarer than `threshold` are seen more often and the
    common ones as before.

    Args:
        labels: (N,) the label of each entry.
        threshold: t in (0, 1]; 0 turns repeating off (all ones).
    Returns:
        (N,) int64 repeats >= 1.
    """
    if not 0.0 <= threshold <= 1.0:
        raise ValueError(f"repeat threshold must be in [0, 1], got {threshold}")
    labels = list(labels)
    if threshold == 0.0 or not labels:
        return np.ones(len(labels), dtype=np.int64)
    names, inverse, counts = np.unique(np.asarray(labels), return_inverse=True, return_counts=True)
    freq = counts / len(labels)
    per_label = np.maximum(1.0, np.sqrt(threshold / freq))
    return np.maximum(1, np.rint(per_label[inverse])).astype(np.int64)


def build_entries(
    clips: Iterable[Clip],
    *,
    min_motion_len: int,
    max_motion_len: int = MAX_MOTION_LEN,
    fps_factor: float = FPS_FACTOR,
) -> list[Entry]:
    """Expand clips into whole-clip and sub-clip entries, filter by length, sort by length.

    Pure function implementing the construction half of the protocol (module docstring).
    A clip is kept iff `min_motion_len <= T < max_motion_len`; so is a sub-clip.
    """
    entries: list[Entry] = []
    used: set[str] = set()

    def keep(n: int) -> bool:
        return min_motion_len <= n < max_motion_len

    for clip in clips:
        total = clip.num_frames
        if not keep(total):
            continue  # the reference drops the clip before looking at its sub-clips
        whole: list[Caption] = []
        for cap in clip.captions:
            if cap.whole_clip:
                whole.append(cap)
                continue
            a, b = int(cap.start * fps_factor), int(cap.end * fps_factor)
            sub = clip.features[a:b]
            if not keep(sub.shape[0]):
                continue
            name, k = f"{clip.name}[{a}:{a + sub.shape[0]}]", 1
            while name in used:
                k += 1
                name = f"{clip.name}[{a}:{a + sub.shape[0]}]~{k}"
            used.add(name)
            entries.append(Entry(name, clip.name, (a, a + sub.shape[0]), sub, (cap,)))
        if whole:
            used.add(clip.name)
            entries.append(Entry(clip.name, clip.name, (0, total), clip.features, tuple(whole)))
    entries.sort(key=lambda e: e.length)  # stable, as the reference's sorted()
    return entries


# -- shared machinery -------------------------------------------------------------------------
def _open_folder(folder: HumanML3DFolder | str | os.PathLike) -> HumanML3DFolder:
    return folder if isinstance(folder, HumanML3DFolder) else HumanML3DFolder(folder)


def _resolve_normalizer(folder: HumanML3DFolder, normalizer: Normalizer | None) -> Normalizer:
    if normalizer is None:
        return folder.normalizer()
    if not isinstance(normalizer, Normalizer):
        raise TypeError(f"normalizer must be a dcmotion.motion.Normalizer, got {type(normalizer)}")
    if normalizer.layout.dim != folder.layout.dim:
        raise ValueError(
            f"normalizer is for skeleton {normalizer.skeleton!r} ({normalizer.layout.dim} "
            f"features), the folder {folder.root} has {folder.layout.dim} ({folder.skeleton!r})"
        )
    return normalizer


def _random_seed() -> int:
    """A seed drawn from torch's global RNG, so `torch.manual_seed` makes seed=None repeatable."""
    return int(torch.randint(0, 2**62, (1,)).item())


class _SeededDataset(Dataset):
    """A Dataset whose per-item randomness comes from its own torch.Generator."""

    normalizer: Normalizer

    def __init__(self, seed: int | None) -> None:
        self.reseed(seed)

    def reseed(self, seed: int | None) -> None:
        """Restart the random stream (e.g. one seed per evaluation replication)."""
        self.seed = _random_seed() if seed is None else int(seed)
        if self.seed < 0:
            raise ValueError(f"seed must be non-negative, got {seed}")
        self._gen: torch.Generator | None = None
        self._gen_owner: tuple[int, int] | None = None
        self.epoch: int | None = getattr(self, "epoch", None)

    def set_epoch(self, epoch: int) -> None:
        """Make every item a pure function of (seed, epoch, index).

        Until this is called, items draw from one stream per worker (a new crop every call).
        After it, item i of epoch e is the same in any process, worker or order: what training
        needs to resume a killed run exactly and to shard an epoch across DDP ranks.
        """
        if epoch < 0:
            raise ValueError(f"epoch must be non-negative, got {epoch}")
        self.epoch = int(epoch)

    def _generator(self) -> torch.Generator:
        info = get_worker_info()
        owner = None if info is None else (info.id, info.seed)
        if self._gen is None or owner != self._gen_owner:
            seed = self.seed
            if info is not None:  # a distinct, reproducible stream per worker (and per epoch)
                seed = int(np.random.SeedSequence([self.seed, info.seed]).generate_state(1)[0])
            self._gen = torch.Generator().manual_seed(seed)
            self._gen_owner = owner
        return self._gen

    def _begin_item(self, index: int) -> None:
        """Select the random stream for item `index` (see `set_epoch`)."""
        if self.epoch is None:
            self._item_gen = None
        else:
            state = np.random.SeedSequence([self.seed, self.epoch, int(index)]).generate_state(2)
            self._item_gen = torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))

    def _randint(self, high: int) -> int:
        """Uniform integer in [0, high)."""
        gen = getattr(self, "_item_gen", None) or self._generator()
        return int(torch.randint(high, (1,), generator=gen).item())

    def __getstate__(self) -> dict:  # workers started with spawn rebuild the generator
        state = self.__dict__.copy()
        state["_gen"], state["_gen_owner"] = None, None
        return state

    def _make_item(
        self, raw: np.ndarray, pad_to: int, caption: str, tokens: Sequence[str], name: str
    ) -> MotionItem:
        """Normalise (m, F) raw rows, then zero-pad to (pad_to, F)."""
        m = raw.shape[0]
        motion = torch.zeros(pad_to, raw.shape[1], dtype=torch.float32)
        motion[:m] = torch.from_numpy(np.ascontiguousarray(self.normalizer.normalize(raw)))
        mask = torch.arange(pad_to) < m
        return MotionItem(motion, m, mask, caption, list(tokens), name)


# -- the two datasets -------------------------------------------------------------------------
class Text2MotionDataset(_SeededDataset):
    """Text-motion pairs with the standard T2M protocol (see the module docstring).

    Args:
        folder: a HumanML3D-format folder (path or `HumanML3DFolder`).
        split: the split file to read, e.g. `"train"`, `"test"`.
        normalizer: applied to every item; default: the folder's `Mean.npy` / `Std.npy`.
        min_motion_len: shortest entry kept, in frames; default: the folder's
            `dataset.json` "protocol" if it states one, else 40 (t2m) / 24 (kit).
        max_motion_len: entries of this many frames or more are dropped (exclusive).
        max_motion_length: padded length of `MotionItem.motion` (rows); crops never exceed it.
        unit_length: crop lengths are multiples of it.
        fps_factor: caption seconds -> frames for sub-clips (the reference's 20, also for kit).
        on_error: `"raise"` or `"skip"` bad clips (listed in `errors`); see `HumanML3DFolder.load`.
        seed: seed of the item randomness; None draws one from torch's global RNG.

    Attributes:
        entries: the `Entry` list, sorted by length (index i of the dataset is entries[i]).
        errors: `(name, reason)` of the clips skipped with `on_error="skip"`.
    """

    def __init__(
        self,
        folder: HumanML3DFolder | str | os.PathLike,
        split: str = "train",
        normalizer: Normalizer | None = None,
        *,
        min_motion_len: int | None = None,
        max_motion_len: int = MAX_MOTION_LEN,
        max_motion_length: int = MAX_MOTION_LENGTH,
        unit_length: int = UNIT_LENGTH,
        fps_factor: float = FPS_FACTOR,
        on_error: OnError = "raise",
        seed: int | None = None,
    ) -> None:
        super().__init__(seed)
        self.folder = _open_folder(folder)
        self.split = split
        self.skeleton = self.folder.skeleton
        if min_motion_len is None:
            # a folder may state its own protocol (dcmotion's dataset cards do)
            min_motion_len = self.folder.protocol.get("min_motion_len")
        if min_motion_len is None:
            if self.skeleton not in MIN_MOTION_LEN:
                raise ValueError(f"no default min_motion_len for skeleton {self.skeleton!r}")
            min_motion_len = MIN_MOTION_LEN[self.skeleton]
        if unit_length < 1 or min_motion_len < unit_length or max_motion_length < unit_length:
            raise ValueError(
                f"need 1 <= unit_length ({unit_length}) <= min_motion_len ({min_motion_len}) "
                f"and unit_length <= max_motion_length ({max_motion_length})"
            )
        self.min_motion_len = int(min_motion_len)
        self.max_motion_len = int(max_motion_len)
        self.max_motion_length = int(max_motion_length)
        self.unit_length = int(unit_length)
        self.fps_factor = float(fps_factor)
        self.normalizer = _resolve_normalizer(self.folder, normalizer)
        loaded = self.folder.load(split, captions=True, on_error=on_error)
        self.errors: list[BadClip] = loaded.errors
        self.entries = build_entries(
            loaded.clips,
            min_motion_len=self.min_motion_len,
            max_motion_len=self.max_motion_len,
            fps_factor=self.fps_factor,
        )

    def repeat_rare(self, threshold: float) -> np.ndarray:
        """Repeat-factor sampling (`repeat_factors`) by the folder's clip labels (`labels.txt`):
        the entries of rare labels are listed several times, so an epoch shows them more often.
        Returns the (N,) repeats of the entries as they were; the entries stay sorted by
        length. Raises ValueError naming the folder when it has no labels or misses a clip."""
        labels = self.folder.labels()
        if labels is None:
            raise ValueError(
                f"{self.folder.root}: no labels.txt ('clip label' lines), which "
                "repeat-factor sampling needs; set data.repeat_threshold=0"
            )
        missing = sorted({e.clip for e in self.entries if e.clip not in labels})
        if missing:
            raise ValueError(
                f"{self.folder.root / 'labels.txt'}: no label for {len(missing)} "
                f"clips of split {self.split!r}, e.g. {missing[0]!r}"
            )
        repeats = repeat_factors([labels[e.clip] for e in self.entries], threshold)
        # copies sit next to their original, so the list stays sorted by length
        self.entries = [e for e, r in zip(self.entries, repeats) for _ in range(int(r))]
        return repeats

    def __len__(self) -> int:
        return len(self.entries)

    @property
    def lengths(self) -> np.ndarray:
        """(N,) entry lengths in frames, ascending (before cropping)."""
        return np.array([e.length for e in self.entries], dtype=np.int64)

    def crop_length(self, length: int) -> int:
        """Draw the crop length m for an entry of `length` frames (the reference's coin2)."""
        unit = self.unit_length
        m = (length // unit) * unit
        double = unit < _COIN_MAX_UNIT and self._randint(3) == 2  # ['single', 'single', 'double']
        if double and m - unit >= unit:
            m -= unit
        return min(m, (self.max_motion_length // unit) * unit)

    def __getitem__(self, index: int) -> MotionItem:
        self._begin_item(index)
        entry = self.entries[index]
        caption = entry.captions[self._randint(len(entry.captions))]
        m = self.crop_length(entry.length)
        start = self._randint(entry.length - m + 1)
        return self._make_item(
            entry.features[start : start + m],
            self.max_motion_length,
            caption.caption,
            caption.tokens,
            entry.name,
        )


class MotionWindowDataset(_SeededDataset):
    """Fixed-size windows for tokenizer training: one random window per clip and item.

    Every clip with at least `window_size` frames is one entry (split-file order); an item is
    `window_size` consecutive frames from a uniform random start, normalised. No captions are
    read. (MoMask's MotionDataset enumerates every start instead; one epoch here is one window
    per clip, as in T2M-GPT's VQMotionDataset.)

    Args:
        folder, split, normalizer, on_error, seed: as for `Text2MotionDataset`.
        window_size: frames per window.

    Items have `motion` (window_size, F), `length` = window_size, an all-True mask, caption "".
    """

    def __init__(
        self,
        folder: HumanML3DFolder | str | os.PathLike,
        split: str = "train",
        normalizer: Normalizer | None = None,
        *,
        window_size: int = WINDOW_SIZE,
        on_error: OnError = "raise",
        seed: int | None = None,
    ) -> None:
        super().__init__(seed)
        if window_size < 1:
            raise ValueError(f"window_size must be >= 1, got {window_size}")
        self.folder = _open_folder(folder)
        self.split = split
        self.skeleton = self.folder.skeleton
        self.window_size = int(window_size)
        self.normalizer = _resolve_normalizer(self.folder, normalizer)
        loaded = self.folder.load(split, captions=False, on_error=on_error)
        self.errors: list[BadClip] = loaded.errors
        self.clips = [c for c in loaded.clips if c.num_frames >= self.window_size]

    def __len__(self) -> int:
        return len(self.clips)

    def __getitem__(self, index: int) -> MotionItem:
        self._begin_item(index)
        clip = self.clips[index]
        start = self._randint(clip.num_frames - self.window_size + 1)
        return self._make_item(
            clip.features[start : start + self.window_size], self.window_size, "", (), clip.name
        )
