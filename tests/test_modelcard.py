"""Model cards and portable metadata: what a pipeline folder says about itself, and that it
names no path of the machine it was built on."""

import json
import re
from pathlib import Path

import pytest

from dcmotion.pipelines.card import (
    absolute_paths,
    copy_dataset_card,
    load_evaluation,
    model_card,
    portable,
    source_names,
)

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "src" / "dcmotion" / "assets" / "model"


def test_absolute_paths_are_found_in_text_and_safetensors_headers(tmp_path):
    (tmp_path / "a.json").write_text(
        json.dumps(
            {
                "dir": "/home/me/data/bandai",
                "rel": "data/x",
                "url": "https://github.com/a/b",
                "w": "C:\\runs\\t",
            }
        )
    )
    (tmp_path / "b.md").write_text("speed in m/s, and/or 1/2; data in ~/.cache/dcmotion\n")
    header = json.dumps({"__metadata__": {"source": "/root/runs/tok"}}).encode()
    (tmp_path / "w.safetensors").write_bytes(
        len(header).to_bytes(8, "little") + header + b"\x00/ab/cd/" * 4
    )  # tensor bytes: not read
    found = sorted(absolute_paths(tmp_path))
    # (JSON writes the Windows path's backslashes doubled)
    assert found == [
        ("a.json", "/home/me/data/bandai"),
        ("a.json", "C:\\\\runs"),
        ("b.md", "~/.cache/dcmotion"),
        ("w.safetensors", "/root/runs/tok"),
    ]
    clean = tmp_path / "clean"
    clean.mkdir()
    (clean / "c.md").write_text("see https://example.org/x/y and docs/results.md, 3 m/s\n")
    assert absolute_paths(clean) == []


def test_portable_names_bundled_stages_and_keeps_only_the_last_component_of_the_rest():
    known = {
        **source_names("tokenizer", "/runs/b49/tok/best"),
        **source_names("length", "/runs/b49/len/last"),
    }
    meta = {
        "tokenizer": "/runs/b49/tok",
        "parents": {"length": {"path": "/runs/b49/len/last", "sha256": "ab"}},
        "data": {"dir": "/home/me/.cache/dcmotion/datasets/bandai-namco", "split": "train"},
        "list": ["/x/y/z.json", "relative/path", 3.5, None],
        "win": "D:\\runs\\evaluator",
    }
    assert portable(meta, known) == {
        "tokenizer": "tokenizer",
        "parents": {"length": {"path": "length", "sha256": "ab"}},
        "data": {"dir": "bandai-namco", "split": "train"},
        "list": ["z.json", "relative/path", 3.5, None],
        "win": "evaluator",
    }


def test_a_dataset_card_is_copied_without_absolute_paths(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    (data / "README.md").write_text("# A dataset\n\n**License: CC BY 4.0.**\n")
    (data / "dataset.json").write_text(
        json.dumps(
            {
                "license": "CC BY 4.0",
                "missing": [["/srv/raw/clip_7.json", "annotation without a BVH file beside it"]],
            }
        )
    )
    assert copy_dataset_card(data, tmp_path / "card") == ["README.md", "dataset.json"]
    card = json.loads((tmp_path / "card" / "dataset.json").read_text())
    assert card["missing"] == [["clip_7.json", "annotation without a BVH file beside it"]]
    assert (tmp_path / "card" / "README.md").read_text() == (data / "README.md").read_text()
    assert absolute_paths(tmp_path / "card") == []


def test_evaluation_files_are_checked(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"model": "x"}')
    with pytest.raises(ValueError, match=r"bad.json: not a `dcmotion evaluate --json` file"):
        load_evaluation(bad)
    with pytest.raises(ValueError, match="nope.json: no such evaluation file"):
        load_evaluation(tmp_path / "nope.json")
    broken = tmp_path / "broken.json"
    broken.write_text("{")
    with pytest.raises(ValueError, match="broken.json: not a readable JSON file"):
        load_evaluation(broken)


# -- the bundled model ---------------------------------------------------------------------------
def _bundled() -> Path:
    if not (BUNDLED / "pipeline.json").is_file():
        pytest.skip("this installation has no bundled model (src/dcmotion/assets/model)")
    return BUNDLED


def test_no_file_of_the_bundled_model_names_an_absolute_path():
    assert absolute_paths(_bundled()) == []


def test_the_bundled_model_card_reports_the_readme_figures_licence_and_training():
    folder = _bundled()
    card = (folder / "README.md").read_text(encoding="utf-8")
    assert "**CC BY-NC 4.0**" in card and "## Intended use" in card and "## Known limits" in card
    # every figure of the README's "Measured" table is in the card, with its command
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    measured = readme[readme.index("**Measured**") : readme.index("## Web demo")]
    figures = re.findall(r"\d+\.\d+±\d+\.\d+", measured)
    assert len(figures) >= 20
    shipped = re.findall(r"(\d+\.\d+)±(\d+\.\d+)", card)
    for figure in figures:  # the README rounds the held-out row (25.9±0.9 for 25.933±0.930)
        mean, ci = figure.split("±")
        digits = len(mean.split(".")[1]), len(ci.split(".")[1])
        assert any(
            f"{float(m):.{digits[0]}f}±{float(c):.{digits[1]}f}" == figure for m, c in shipped
        ), f"{figure} of the README is not in the model card"
    assert re.search(r"--replications 20 --lengths (gt|both) --mm-prompts 32 --mm-repeats 10", card)
    # the training table holds each checkpoint's own step and epoch
    for name in ("tokenizer", "generator", "diffusion", "length"):
        meta = json.loads((folder / name / "model.json").read_text())
        max_steps = meta["config"]["train"]["max_steps"]
        row = f"| {name} | {meta['step']} | {meta['epoch']} | {max_steps} |"
        assert row in card


def test_the_bundled_card_agrees_with_what_model_card_writes_for_it():
    """The shipped card is `model_card`'s, with the measured metrics (and two measured limits)
    written in: every other section is what `dcmotion bundle` would write."""
    folder = _bundled()
    shipped = (folder / "README.md").read_text(encoding="utf-8")
    written = model_card(folder)
    for section in ("## Training data", "## Licence", "## Intended use"):
        start = written.index(section)
        end = written.index("\n## ", start + 1)
        assert written[start:end] in shipped, section
    for line in written[written.index("## Known limits") :].splitlines():
        assert line in shipped
