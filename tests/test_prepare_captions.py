"""Captions from labels: every label phrased, deterministic, tagged like HumanML3D."""

import pytest

from dcmotion.prepare.captions import (
    CONTENT_PHRASES,
    STYLE_PHRASES,
    UnknownLabelError,
    make_captions,
    tag_caption,
    tag_captions,
)
from tests.conftest import HUMANML3D_REF, require

BANDAI_CONTENTS = [
    "walk",
    "run",
    "dash",
    "walk-back",
    "walk-left",
    "walk-right",
    "bow",
    "bye",
    "byebye",
    "guide",
    "respond",
    "call",
    "punch",
    "kick",
    "slash",
    "dance-long",
    "dance-short",
    "walk-turn-left",
    "walk-turn-right",
    "wave-both-hands",
    "wave-left-hand",
    "wave-right-hand",
    "raise-up-both-hands",
    "raise-up-left-hand",
    "raise-up-right-hand",
]
BANDAI_STYLES = [
    "normal",
    "happy",
    "sad",
    "angry",
    "proud",
    "not-confident",
    "masculinity",
    "feminine",
    "childish",
    "old",
    "tired",
    "active",
    "musical",
    "giant",
    "chimpira",
    "elderly",
    "exhausted",
    "masculine",
    "youthful",
]


def test_every_bandai_namco_label_has_several_phrasings():
    for content in BANDAI_CONTENTS:
        assert len(CONTENT_PHRASES[content]) >= 3, content
    for style in BANDAI_STYLES:
        assert len(STYLE_PHRASES[style]) >= 3, style


@pytest.mark.parametrize("content", BANDAI_CONTENTS)
def test_three_distinct_deterministic_captions(content):
    caps = make_captions(content, "tired", key=f"clip_{content}")
    assert len(caps) == 3 and len(set(caps)) == 3
    assert caps == make_captions(content, "tired", key=f"clip_{content}")
    assert all(c.endswith(".") and c == c.lower() for c in caps)


@pytest.mark.parametrize(
    "content, style, words",
    [
        ("walk-back", "normal", ["back"]),
        ("walk-left", "normal", ["left"]),
        ("wave-right-hand", "normal", ["right"]),
        ("raise-up-left-hand", "normal", ["left"]),
        ("walk", "chimpira", ["thug", "punk"]),
        ("walk", "giant", ["giant", "heav"]),
        ("walk", "musical", ["musical", "stage", "theatrical"]),
        ("run", "elderly", ["old", "elderly"]),
    ],
)
def test_labels_are_rendered_with_their_meaning(content, style, words):
    for i in range(5):
        for cap in make_captions(content, style, key=f"{content}_{style}_{i}"):
            assert any(w in cap for w in words), cap


def test_unknown_labels_are_named():
    with pytest.raises(UnknownLabelError, match="'moonwalk'"):
        make_captions("moonwalk", "normal", key="x")
    with pytest.raises(UnknownLabelError, match="'sleepy'"):
        make_captions("walk", "sleepy", key="x")


def test_tagging_reproduces_humanml3d_tokens():
    """text_process.py's rules (spaCy 3.8 here vs 2.3.4 upstream) on the released captions."""
    lines = require(HUMANML3D_REF / "texts" / "000000.txt").read_text().splitlines()
    captions = [line.split("#")[0] for line in lines]
    expected = [line.split("#")[1].split(" ") for line in lines]
    assert tag_captions(captions) == expected


def test_tagging_rules():
    tokens = tag_caption("a person walks to the left, waving 2 hands.")
    assert tokens[:3] == ["a/DET", "person/NOUN", "walk/VERB"]
    assert "left/NOUN" in tokens or "left/ADJ" in tokens  # never lemmatised
    assert not any(t.startswith("2/") for t in tokens)  # non-alphabetic tokens dropped
    assert tag_caption("a person walks backwards")[-1].startswith("backwards/")
