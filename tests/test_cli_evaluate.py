"""`dcmotion train evaluator` and `dcmotion evaluate` through the CLI."""

import json

import pytest

from dcmotion.app.assets import default_model
from dcmotion.app.cli import main
from tests.test_evaluation_stage import TINY, glove, toy_folder  # noqa: F401

pytestmark = pytest.mark.usefixtures("one_thread")

OVERRIDES = [f"model.{k}={v}" for k, v in TINY.items()] + [
    "data.min_motion_len=24",
    "data.max_motion_length=64",
    "train.max_steps=4",
    "train.batch_size=16",
    "train.val_every=4",
    "train.save_every=4",
    "train.progress=false",
    "autoencoder.train.max_steps=4",
    "autoencoder.train.batch_size=16",
    "autoencoder.train.val_every=4",
    "autoencoder.train.save_every=4",
    "autoencoder.train.progress=false",
    "matching.val_replications=1",
]


@pytest.fixture(scope="module")
def evaluator_run(toy_folder, glove, tmp_path_factory):  # noqa: F811
    out = tmp_path_factory.mktemp("cli_eval") / "evaluator"
    assert (
        main(
            [
                "train",
                "evaluator",
                "--data",
                str(toy_folder),
                "--out",
                str(out),
                "words.vectorizer=glove",
                f"words.path={glove}",
                *OVERRIDES,
            ]
        )
        == 0
    )
    assert (out / "movement" / "last").is_dir() and (out / "matching" / "last").is_dir()
    return out


def test_real_only_evaluation_writes_json_and_table(evaluator_run, toy_folder, tmp_path):  # noqa: F811
    js, md = tmp_path / "r.json", tmp_path / "r.md"
    assert (
        main(
            [
                "evaluate",
                "--real-only",
                "--evaluator",
                str(evaluator_run),
                "--data",
                str(toy_folder),
                "--split",
                "train",
                "--replications",
                "2",
                "--diversity-pairs",
                "20",
                "--json",
                str(js),
                "--table",
                str(md),
            ]
        )
        == 0
    )
    data = json.loads(js.read_text())
    assert set(data["rows"]) == {"Real"} and data["protocol"]["replications"] == 2
    assert data["command"][:2] == ["evaluate", "--real-only"]  # what a model card quotes
    assert data["command"][data["command"].index("--replications") + 1] == "2"
    assert data["rows"]["Real"]["r_precision_top1"]["ci95"] >= 0
    assert md.read_text().startswith("**train split")
    # never overwrites without --force
    assert (
        main(
            [
                "evaluate",
                "--real-only",
                "--evaluator",
                str(evaluator_run),
                "--data",
                str(toy_folder),
                "--split",
                "train",
                "--replications",
                "1",
                "--diversity-pairs",
                "20",
                "--json",
                str(js),
            ]
        )
        == 2
    )


def test_model_evaluation_with_both_length_modes(evaluator_run, toy_folder, tmp_path):  # noqa: F811
    model = default_model()
    if model is None:
        pytest.skip("this installation has no bundled model (src/dcmotion/assets/model)")
    js = tmp_path / "r.json"
    assert (
        main(
            [
                "evaluate",
                "--model",
                str(model),
                "--evaluator",
                str(evaluator_run),
                "--data",
                str(toy_folder),
                "--split",
                "train",
                "--replications",
                "1",
                "--lengths",
                "both",
                "--diversity-pairs",
                "20",
                "--mm-prompts",
                "2",
                "--mm-repeats",
                "2",
                "--mm-pairs",
                "2",
                "--diffusion-steps",
                "2",
                "--name",
                "DC",
                "--json",
                str(js),
            ]
        )
        == 0
    )
    rows = json.loads(js.read_text())["rows"]
    assert set(rows) == {"Real", "DC (GT lengths)", "DC (predicted lengths)"}
    assert "multimodality" in rows["DC (GT lengths)"]


def test_workers_share_the_replications_and_give_one_process_s_result(
    evaluator_run, toy_folder, tmp_path
):  # noqa: F811
    """--workers 2: replications 0, 2 in one process and 1 in another, each seeded by its index,
    so every per-replication figure and the summary equal the single process's (one thread
    each); a worker's error reaches the caller."""
    model = default_model()
    if model is None:
        pytest.skip("this installation has no bundled model (src/dcmotion/assets/model)")
    common = [
        "evaluate",
        "--model",
        str(model),
        "--evaluator",
        str(evaluator_run),
        "--data",
        str(toy_folder),
        "--split",
        "val",
        "--replications",
        "3",
        "--diversity-pairs",
        "20",
        "--mm-prompts",
        "2",
        "--mm-repeats",
        "2",
        "--mm-pairs",
        "2",
        "--diffusion-steps",
        "2",
        "--threads",
        "1",
    ]
    one, two = tmp_path / "one.json", tmp_path / "two.json"
    assert main([*common, "--json", str(one)]) == 0
    assert main([*common, "--workers", "2", "--json", str(two)]) == 0
    a, b = json.loads(one.read_text()), json.loads(two.read_text())
    assert b["workers"] == 2 and a["workers"] == 1
    assert a["runs"] == b["runs"] and a["rows"] == b["rows"] and a["protocol"] == b["protocol"]
    assert len(b["runs"]["gt"]["Model"]) == 3
    bad = [*common, "--workers", "2", "--split", "nope", "--json", str(tmp_path / "bad.json")]
    assert main(bad) == 1  # a runtime error: the dataset has no such split
    assert not (tmp_path / "bad.json").exists()


def test_merging_refuses_parts_that_do_not_fit():
    from dcmotion.evaluation.t2m import merge_results

    part = {
        "protocol": {"replications": 3},
        "replication_indices": [0, 1],
        "replications": {"Real": [{}, {}]},
        "physical_replications": {"Real": [{}, {}]},
        "seconds": 1.0,
    }
    with pytest.raises(ValueError, match=r"cover replications \[0, 1\], expected each of 0..2"):
        merge_results([part])
    with pytest.raises(ValueError, match="different protocols"):
        merge_results([part, {**part, "protocol": {"replications": 4}}])
    with pytest.raises(ValueError, match="no evaluation parts"):
        merge_results([])


@pytest.mark.parametrize(
    "extra, message, code",
    [  # 1: the data cannot serve the request (runtime); 2: the options are wrong (usage)
        (["--split", "nope"], "no split 'nope'", 1),
        (["--split", "train", "--diversity-pairs", "300"], "diversity pairs", 1),
        (["--official-evaluator", "x"], "needs --glove", 2),
        (["--workers", "0"], "--workers must be at least 1, got 0", 2),
        (["--replications", "0"], "--replications must be at least 1, got 0", 2),
    ],
)
def test_evaluate_bad_input(evaluator_run, toy_folder, capsys, extra, message, code):  # noqa: F811
    args = ["evaluate", "--real-only", "--data", str(toy_folder), "--replications", "1"]
    if "--official-evaluator" not in extra:
        args += ["--evaluator", str(evaluator_run)]
    assert main([*args, *extra]) == code
    assert message in capsys.readouterr().err


def test_evaluate_missing_data_and_evaluator(tmp_path, capsys):
    assert main(["evaluate", "--real-only", "--data", str(tmp_path / "none")]) == 2
    assert "no such dataset folder" in capsys.readouterr().err
    assert (
        main(
            [
                "evaluate",
                "--real-only",
                "--data",
                str(tmp_path),
                "--evaluator",
                str(tmp_path / "nothing"),
            ]
        )
        == 1
    )
