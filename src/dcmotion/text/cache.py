"""An on-disk cache of text features for training: each unique caption is encoded once, ever.

Training sees the same captions every epoch; encoding them once and reading the vectors back
turns the text encoder into a table lookup. The cache has the encoder's `encode` interface, so a
training loop can use either.

Layout, one folder per encoder identity under a root (caches of several encoders live side by
side; one is never read for another):

    root/<name>-<identity hash[:16]>/
        index.json                  format, the encoder's full identity, the shards, and
                                    key -> [shard, row] with key = sha256(identity hash + text)
        shard-<random>.safetensors  pooled (n, C); with tokens: tokens (sum of lengths, C') and
                                    lengths (n,), the rows of each text's real tokens back to back

Every shard and the index are written to a temporary file and renamed (`atomic_path`), the shard
first, so the index never names a missing shard and an interrupted run leaves the previous cache
intact. New features are kept in memory and written as one shard by `flush()` (automatically
every `flush_every` new texts, and on leaving a `with` block). A cache whose index records
another identity raises; a missing or unreadable shard is reported with a warning and its texts
are encoded again (the cache only holds derived data).

Several processes may write one cache: `flush` merges with the index on disk, so each keeps the
others' entries except in a race between two flushes, where the lost entries are simply encoded
again later. For DDP, build it on rank 0 (`build(all_captions)`) before the other ranks open it.

Sizes: pooled costs C * 4 bytes per caption (1.5 kB for MiniLM; HumanML3D's ~87k captions are
~130 MB); tokens cost about 15 tokens * C' * 4 bytes more per caption (~2 GB for HumanML3D), so
they are only stored when asked for (`tokens=True`).
"""

from __future__ import annotations

import hashlib
import json
import os
import uuid
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor

from dcmotion.io.files import atomic_path, atomic_write_text
from dcmotion.text.encoders import TextEncoder, TextFeatures, check_texts, identity_hash

__all__ = ["TextFeatureCache", "TextCacheError", "CACHE_FORMAT"]

CACHE_FORMAT = "dcmotion-text-cache"
CACHE_VERSION = 1
INDEX = "index.json"


class TextCacheError(ValueError):
    """A cache folder that cannot be used with this encoder."""


class TextFeatureCache:
    """text -> TextFeatures of one encoder, computed once per unique caption and kept on disk.

    Args:
        root: folder holding the caches of any number of encoders.
        encoder: computes what is missing. Without it (read-only use, e.g. in data-loader workers
            after the cache was built) give `identity`, and a missing text is a KeyError.
        identity: the encoder identity (`encoder.identity()`), when no encoder is given.
        tokens: also keep per-word features; otherwise `encode` returns tokens and mask None.
        flush_every: write a shard once this many new texts are held in memory.

    Features come back on the CPU, float32 (move the batch with `TextFeatures.to`).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        encoder: TextEncoder | None = None,
        *,
        identity: dict[str, Any] | None = None,
        tokens: bool = False,
        flush_every: int = 4096,
    ) -> None:
        if (encoder is None) == (identity is None):
            raise ValueError("give exactly one of encoder or (read-only use) identity")
        self.encoder = encoder
        self.identity = encoder.identity() if encoder is not None else dict(identity)
        self.tokens = tokens
        self.flush_every = flush_every
        self._hash = identity_hash(self.identity)
        self.folder = Path(root) / f"{self.identity['name']}-{self._hash[:16]}"
        # key -> (pooled (C,), tokens (l, C') or None); rows are views into loaded shards
        self._entries: dict[str, tuple[Tensor, Tensor | None]] = {}
        self._pending: dict[str, tuple[Tensor, Tensor | None]] = {}
        self._load()

    # --- public -----------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._entries) + len(self._pending)

    def __contains__(self, text: str) -> bool:
        return self._has(self._key(text))

    def __enter__(self) -> TextFeatureCache:
        return self

    def __exit__(self, *exc: object) -> None:
        self.flush()

    def encode(self, texts: Sequence[str], *, batch_size: int = 64) -> TextFeatures:
        """Features of B texts, encoding only those not cached yet.

        Returns pooled (B, C) and, with `tokens=True`, tokens (B, L, C') and mask (B, L), L the
        longest of these texts; on the CPU.
        """
        texts = check_texts(texts)
        keys = [self._key(t) for t in texts]
        self._compute({k: t for k, t in zip(keys, texts) if not self._has(k)}, batch_size)
        rows = [self._pending.get(k) or self._entries[k] for k in keys]
        dim = int(self.identity["dim"])
        pooled = torch.stack([r[0] for r in rows]) if rows else torch.zeros(0, dim)
        if not self.tokens:
            return TextFeatures(pooled)
        longest = max((r[1].shape[0] for r in rows), default=0)
        tokens = torch.zeros(len(rows), longest, int(self.identity["token_dim"]))
        mask = torch.zeros(len(rows), longest, dtype=torch.bool)
        for i, (_, tok) in enumerate(rows):
            tokens[i, : tok.shape[0]] = tok
            mask[i, : tok.shape[0]] = True
        return TextFeatures(pooled, tokens, mask)

    __call__ = encode

    def build(self, texts: Sequence[str], *, batch_size: int = 64) -> int:
        """Encode every text not cached yet and write the cache; returns how many were encoded."""
        texts = check_texts(texts)
        missing = {}
        for text in texts:
            key = self._key(text)
            if not self._has(key):
                missing[key] = text
        self._compute(missing, batch_size)
        self.flush()
        return len(missing)

    def flush(self) -> None:
        """Write the features computed since the last flush as one shard and update the index."""
        if not self._pending:
            return
        keys = list(self._pending)
        values = [self._pending[k] for k in keys]
        tensors = {"pooled": torch.stack([v[0] for v in values]).contiguous()}
        if self.tokens:
            tensors["tokens"] = torch.cat([v[1] for v in values]).contiguous()
            tensors["lengths"] = torch.tensor([v[1].shape[0] for v in values], dtype=torch.long)
        shard = f"shard-{uuid.uuid4().hex[:16]}.safetensors"
        self.folder.mkdir(parents=True, exist_ok=True)
        with atomic_path(self.folder / shard) as tmp:
            save_file(tensors, str(tmp), metadata={"format": CACHE_FORMAT, "encoder": self._hash})
        # merge with what other processes may have written since this one read the index
        index = self._read_index() or self._empty_index()
        index["shards"][shard] = {"count": len(keys), "tokens": self.tokens}
        for row, key in enumerate(keys):
            index["entries"][key] = [shard, row]
        atomic_write_text(self.folder / INDEX, json.dumps(index))
        self._entries.update(self._pending)
        self._pending = {}

    # --- internals --------------------------------------------------------------------------

    def _key(self, text: str) -> str:
        return hashlib.sha256(f"{self._hash}\n{text}".encode()).hexdigest()

    def _has(self, key: str) -> bool:
        entry = self._pending.get(key) or self._entries.get(key)
        return entry is not None and (not self.tokens or entry[1] is not None)

    def _compute(self, missing: dict[str, str], batch_size: int) -> None:
        """Encode {key: text} and hold the results in memory until the next flush."""
        if not missing:
            return
        if self.encoder is None:
            first = next(iter(missing.values()))
            raise KeyError(
                f"{len(missing)} texts are not in the cache {self.folder} and it was opened "
                f"without an encoder (first: {first!r})"
            )
        feats = self.encoder.encode(list(missing.values()), batch_size=batch_size).to("cpu")
        lengths = feats.mask.sum(1).tolist()
        for i, key in enumerate(missing):
            tokens = feats.tokens[i, : lengths[i]].clone() if self.tokens else None
            self._pending[key] = (feats.pooled[i].clone(), tokens)
        if len(self._pending) >= self.flush_every:
            self.flush()

    def _empty_index(self) -> dict[str, Any]:
        return {
            "format": CACHE_FORMAT,
            "version": CACHE_VERSION,
            "encoder": self.identity,
            "shards": {},
            "entries": {},
        }

    def _read_index(self) -> dict[str, Any] | None:
        path = self.folder / INDEX
        if not path.is_file():
            return None
        try:
            index = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise TextCacheError(
                f"{path}: unreadable cache index ({exc}); delete {self.folder} to rebuild it"
            ) from None
        if index.get("format") != CACHE_FORMAT or index.get("version") != CACHE_VERSION:
            raise TextCacheError(
                f"{path}: not a {CACHE_FORMAT} v{CACHE_VERSION} index "
                f"(format {index.get('format')!r}, version {index.get('version')!r})"
            )
        if index.get("encoder") != self.identity:
            raise TextCacheError(
                f"{path}: this cache was built with another text encoder ({index.get('encoder')}),"
                f" not {self.identity}; it is never used for another encoder"
            )
        return index

    def _load(self) -> None:
        index = self._read_index()
        if index is None:
            return
        by_shard: dict[str, list[tuple[int, str]]] = {}
        for key, (shard, row) in index["entries"].items():
            by_shard.setdefault(shard, []).append((row, key))
        for shard, rows in by_shard.items():
            tensors = self._load_shard(shard, index["shards"].get(shard, {}))
            if tensors is None:
                continue
            pooled, tokens, lengths = tensors
            starts = torch.cumsum(lengths, 0) - lengths if lengths is not None else None
            for row, key in rows:
                tok = None
                if tokens is not None:
                    tok = tokens[starts[row] : starts[row] + lengths[row]]
                self._entries[key] = (pooled[row], tok)

    def _load_shard(
        self, shard: str, info: dict
    ) -> tuple[Tensor, Tensor | None, Tensor | None] | None:
        path = self.folder / shard
        try:
            tensors = load_file(str(path))
            pooled = tensors["pooled"]
            tokens, lengths = tensors.get("tokens"), tensors.get("lengths")
            ok = (
                pooled.ndim == 2
                and pooled.shape == (info.get("count"), self.identity["dim"])
                and (tokens is None or int(lengths.sum()) == tokens.shape[0])
            )
        except (OSError, SafetensorError, KeyError) as exc:
            ok, reason = False, f"{type(exc).__name__}: {exc}"
        else:
            reason = f"unexpected contents {sorted(tensors)} with pooled {tuple(pooled.shape)}"
        if not ok:
            warnings.warn(
                f"{path}: unusable cache shard ({reason}); its texts will be encoded again",
                stacklevel=3,
            )
            return None
        return pooled, tokens, lengths
