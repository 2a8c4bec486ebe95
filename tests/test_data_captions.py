"""Caption lines `caption#word/POS ...#start#end`: parsing, formatting, and errors that locate the
problem (file, line number, line, expected format)."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from dcmotion.data import (
    Caption,
    CaptionFormatError,
    format_caption_line,
    format_captions,
    parse_caption_line,
    parse_captions,
    read_captions,
    write_captions,
)
from dcmotion.io.files import MotionFileError

REFERENCE = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "humanml3d-reference"
REFERENCE_TEXT = REFERENCE / "texts" / "000000.txt"


def reference_text() -> str:
    if not REFERENCE_TEXT.is_file():
        pytest.skip(f"reference caption file not present: {REFERENCE_TEXT}")
    return REFERENCE_TEXT.read_text(encoding="utf-8")


def test_real_caption_file_round_trips_line_for_line():
    text = reference_text()
    lines = [line for line in text.splitlines() if line.strip()]
    captions = [parse_caption_line(line) for line in lines]
    assert len(captions) == 4
    assert [format_caption_line(c) for c in captions] == lines
    assert format_captions(read_captions(REFERENCE_TEXT)) == text


def test_real_caption_fields():
    first = parse_captions(reference_text())[0]
    assert first.caption == "a man kicks something or someone with his left leg."
    assert first.tokens[:3] == ("a/DET", "man/NOUN", "kick/VERB")
    assert first.pairs[-2:] == (("left", "ADJ"), ("leg", "NOUN"))
    assert (first.start, first.end) == (0.0, 0.0) and first.whole_clip


def test_sub_clip_times_are_seconds_and_round_trip():
    line = "a person walks then stops#a/DET person/NOUN walk/VERB then/ADV stop/VERB#1.5#4.25"
    cap = parse_caption_line(line)
    assert (cap.start, cap.end) == (1.5, 4.25) and not cap.whole_clip
    assert format_caption_line(cap) == line


def test_nan_times_read_as_zero_like_the_reference():
    cap = parse_caption_line("someone jumps#someone/PRON jump/VERB#nan#nan")
    assert cap.start == 0.0 and cap.end == 0.0 and cap.whole_clip
    assert not math.isnan(cap.start)


def test_empty_lines_are_ignored_and_whitespace_stripped():
    text = "\nwave#wave/VERB#0.0#0.0\n   \n  run#run/VERB#0.0#0.0  \n\n"
    assert [c.caption for c in parse_captions(text)] == ["wave", "run"]


def test_caption_without_tokens_is_allowed():
    cap = parse_caption_line("...!#  #0.0#0.0")
    assert cap.tokens == ()
    assert format_caption_line(cap) == "...!##0.0#0.0"


@pytest.mark.parametrize(
    "line, why",
    [
        ("a man walks#a/DET man/NOUN walk/VERB#0.0", "found 3"),
        ("a man walks#a/DET#man/NOUN#0.0#0.0", "found 5"),
        ("a man walks#a/DET man/NOUN#zero#0.0", "start time 'zero'"),
        ("a man walks#a/DET man/NOUN#0.0#", "end time ''"),
        ("a man walks#a/DET man walk/VERB#0.0#0.0", "'man' is not of the form word/POS"),
        ("a man walks#a/DET man/#0.0#0.0", "'man/' is not of the form word/POS"),
        ("a man walks#a/DET#-1.0#2.0", "start time -1.0"),
        ("a man walks#a/DET#0.0#inf", "end time inf"),
        ("   #a/DET#0.0#0.0", "non-empty caption"),
    ],
)
def test_bad_line_error_names_file_line_number_line_and_format(tmp_path, line, why):
    path = tmp_path / "texts" / "clip7.txt"
    path.parent.mkdir()
    path.write_text("ok line#ok/ADJ line/NOUN#0.0#0.0\n\n" + line + "\n", encoding="utf-8")
    with pytest.raises(CaptionFormatError) as err:
        read_captions(path)
    msg = str(err.value)
    assert f"{path}:3" in msg  # the blank line 2 still counts
    assert line.strip() in msg
    assert why in msg
    assert "caption#word/POS" in msg
    assert isinstance(err.value, MotionFileError)  # one error family for unusable files


def test_missing_and_non_utf8_files_are_named(tmp_path):
    with pytest.raises(MotionFileError, match="nope.txt: no such caption file"):
        read_captions(tmp_path / "nope.txt")
    bad = tmp_path / "latin1.txt"
    bad.write_bytes("caf\xe9#caf\xe9/NOUN#0.0#0.0\n".encode("latin-1"))
    with pytest.raises(CaptionFormatError, match="latin1.txt: not UTF-8"):
        read_captions(bad)


def test_write_then_read_round_trip(tmp_path):
    captions = [
        Caption("a man kicks.", ("a/DET", "man/NOUN", "kick/VERB")),
        Caption("then he turns left", ["then/ADV", "he/PRON", "turn/VERB", "left/ADV"], 2, 5.5),
    ]
    path = tmp_path / "t" / "x.txt"
    write_captions(path, captions)
    assert read_captions(path) == captions
    assert path.read_text().splitlines()[1] == (
        "then he turns left#then/ADV he/PRON turn/VERB left/ADV#2.0#5.5"
    )
    assert [p.name for p in path.parent.iterdir()] == ["x.txt"]  # no temporary left behind


@pytest.mark.parametrize(
    "kwargs, why",
    [
        (dict(caption="one # two"), "contains '#'"),
        (dict(caption="one\ntwo"), "contains '\\n'"),
        (dict(caption="ok", tokens=("bad token/NOUN",)), "whitespace"),
        (dict(caption="ok", start=math.nan), "start time nan"),
    ],
)
def test_caption_rejects_what_the_line_format_cannot_hold(kwargs, why):
    with pytest.raises(ValueError, match=re.escape(why)):
        Caption(**kwargs)


def test_tokens_must_be_a_sequence_not_a_string():
    with pytest.raises(TypeError):
        Caption("walk", "walk/VERB")  # type: ignore[arg-type]


def test_error_text_survives_colons_in_the_caption():
    with pytest.raises(CaptionFormatError, match="token 'walks' is not of the form word/POS"):
        parse_caption_line("note: he walks#he/PRON walks#0.0#0.0", path="t.txt", line_number=1)
