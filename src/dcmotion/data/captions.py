"""Caption files of HumanML3D / KIT-ML: `texts/<name>.txt`, one caption per line.

Each line has four fields separated by `#`:

    a man kicks with his left leg.#a/DET man/NOUN kick/VERB with/ADP ... leg/NOUN#0.0#0.0
    |- caption (original, lower)  |- spaCy tokens `word/POS`, space-separated   |- start#end (s)

`start#end` in seconds select a sub-clip of the motion; `0.0#0.0` means the whole clip (KIT-ML
captions always have it). As in the reference loaders, a NaN start or end is read as 0. Empty
lines are ignored. `format_caption_line` writes the same format, so parse -> format returns
the original line for every line written by HumanML3D's `text_process.py`.

Parsing is strict where the reference would silently misread a line: a `#` inside the caption
(the reference splits on every `#`), a token without `/POS`, or a time that is not a
non-negative number is an error that names the file, the line number and the line.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from dcmotion.io.files import MotionFileError, atomic_write_text

__all__ = [
    "Caption",
    "CaptionFormatError",
    "parse_caption_line",
    "format_caption_line",
    "parse_captions",
    "format_captions",
    "read_captions",
    "write_captions",
]

_FIELD_SEP = "#"
_TOKEN_SEP = " "
_POS_SEP = "/"
_EXPECTED = "caption#word/POS word/POS ...#start#end (start, end in seconds)"


class CaptionFormatError(MotionFileError):
    """A caption line or caption file that does not follow `caption#tokens#start#end`."""


@dataclass(frozen=True)
class Caption:
    """One caption line.

    Attributes:
        caption: the original sentence.
        tokens: spaCy tokens as `"word/POS"` strings (lemmatised nouns and verbs, coarse POS).
        start: start of the described span in seconds (0 with `end` 0: the whole clip).
        end: end of the described span in seconds.
    """

    caption: str
    tokens: tuple[str, ...] = ()
    start: float = 0.0
    end: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.tokens, str):
            raise TypeError("Caption.tokens must be a sequence of 'word/POS' strings, not a str")
        object.__setattr__(self, "tokens", tuple(self.tokens))
        object.__setattr__(self, "start", float(self.start))
        object.__setattr__(self, "end", float(self.end))
        problem = _problem(self.caption, self.tokens, self.start, self.end)
        if problem:
            raise ValueError(f"invalid caption {self.caption!r}: {problem}")

    @property
    def whole_clip(self) -> bool:
        """True for `0.0#0.0`: the caption describes the whole clip, not a sub-clip."""
        return self.start == 0.0 and self.end == 0.0

    @property
    def pairs(self) -> tuple[tuple[str, str], ...]:
        """The tokens as `(word, POS)` pairs."""
        return tuple(tuple(t.rsplit(_POS_SEP, 1)) for t in self.tokens)  # type: ignore[misc]


def _problem(caption: str, tokens: tuple, start: float, end: float) -> str | None:
    """What is wrong with a caption's fields, or None: shared by the parser and `Caption`."""
    if not isinstance(caption, str) or not caption.strip():
        return "expected a non-empty caption"
    for bad in (_FIELD_SEP, "\n", "\r"):
        if bad in caption:
            return f"the caption contains {bad!r}, which the line format cannot hold"
    for tok in tokens:
        if not isinstance(tok, str):
            return f"token {tok!r} is not a 'word/POS' string"
        word, sep, pos = tok.rpartition(_POS_SEP)
        if not (sep and word and pos and _POS_SEP not in word):
            return f"token {tok!r} is not of the form word/POS"
        if any(ch.isspace() for ch in tok) or _FIELD_SEP in tok:
            return f"token {tok!r} contains whitespace or '#'"
    for label, value in (("start", start), ("end", end)):
        if not math.isfinite(value) or value < 0:
            return f"{label} time {value!r} is not a non-negative number of seconds"
    return None


def _where(path: str | os.PathLike | None, line_number: int | None) -> str:
    where = str(path) if path is not None else "<caption>"
    return f"{where}:{line_number}" if line_number is not None else where


def parse_caption_line(
    line: str, *, path: str | os.PathLike | None = None, line_number: int | None = None
) -> Caption:
    """Parse one `caption#word/POS ...#start#end` line (surrounding whitespace is stripped).

    Args:
        line: the line.
        path, line_number: only used in error messages (1-based line number).

    Raises:
        CaptionFormatError: naming the file, line number, the line and the expected format.
    """
    text = line.strip()

    def fail(why: str) -> CaptionFormatError:
        return CaptionFormatError(
            f"{_where(path, line_number)}: {why} in caption line {text!r}; expected {_EXPECTED}"
        )

    fields = text.split(_FIELD_SEP)
    if len(fields) != 4:
        raise fail(f"found {len(fields)} '#'-separated field(s), expected 4")
    caption, tokens, start_s, end_s = fields
    times = []
    for label, s in (("start", start_s), ("end", end_s)):
        try:
            value = float(s)
        except ValueError:
            raise fail(f"{label} time {s!r} is not a number") from None
        times.append(0.0 if math.isnan(value) else value)  # the reference's NaN -> 0 rule
    token_list = tuple(tokens.split())
    problem = _problem(caption, token_list, times[0], times[1])
    if problem:
        raise fail(problem)
    return Caption(caption, token_list, times[0], times[1])


def format_caption_line(caption: Caption) -> str:
    """The line for one caption (no newline): `caption#word/POS ...#start#end`.

    Times are written as Python writes floats (`0.0`, `3.5`), which is what HumanML3D wrote.
    """
    return _FIELD_SEP.join(
        [caption.caption, _TOKEN_SEP.join(caption.tokens), repr(caption.start), repr(caption.end)]
    )


def parse_captions(text: str, *, path: str | os.PathLike | None = None) -> list[Caption]:
    """All captions of a file's text, in order; empty lines are ignored."""
    return [
        parse_caption_line(line, path=path, line_number=i)
        for i, line in enumerate(text.splitlines(), start=1)
        if line.strip()
    ]


def format_captions(captions: Iterable[Caption]) -> str:
    """A caption file's text: one line per caption, each ending in a newline."""
    return "".join(format_caption_line(c) + "\n" for c in captions)


def read_captions(path: str | os.PathLike) -> list[Caption]:
    """Read a `texts/<name>.txt` file (UTF-8).

    Raises:
        MotionFileError: the file does not exist.
        CaptionFormatError: it is not UTF-8 text or a line does not parse.
    """
    path = Path(path)
    if not path.is_file():
        raise MotionFileError(f"{path}: no such caption file")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise CaptionFormatError(f"{path}: not UTF-8 text ({exc}); expected {_EXPECTED}") from None
    return parse_captions(text, path=path)


def write_captions(path: str | os.PathLike, captions: Iterable[Caption]) -> None:
    """Write captions to `path` atomically, in the format `read_captions` reads."""
    atomic_write_text(path, format_captions(captions))
