"""Training the text-conditioned stages on a frozen tokenizer (tiny sizes, real MiniLM)."""

import pytest
import torch

from dcmotion.cli import main
from dcmotion.generators.stage import load_generator
from dcmotion.text import load_text_encoder
from dcmotion.tokenizer.stage import load_tokenizer
from dcmotion.training import CheckpointError, load_checkpoint
from tests.test_ablation import TINY as TINY_TOKENIZER
from tests.test_tokenizer import tiny_folder  # noqa: F401  (module-scoped fixture)

SMALL = ["model.d_model=32", "model.num_layers=2", "model.num_heads=2", "model.ff_size=64",
         "data.max_motion_length=64", "data.min_motion_len=24", "train.batch_size=4",
         "train.max_steps=3", "train.val_every=3", "train.save_every=3",
         "train.progress=false", "train.warmup_steps=0"]  # fmt: skip


def _tokenizer(folder, out, seed=0):
    args = ["train", "tokenizer", "--data", str(folder), "--out", str(out), *TINY_TOKENIZER,
            "train.max_steps=2", f"train.seed={seed}"]  # fmt: skip
    assert main(args) == 0
    return out


@pytest.fixture(scope="module")
def tokenizer_run(tiny_folder, tmp_path_factory):  # noqa: F811
    return _tokenizer(tiny_folder, tmp_path_factory.mktemp("tok") / "run")


@pytest.mark.parametrize("stage", ["generator", "ar", "length"])
def test_stages_train_and_record_their_parents(stage, tiny_folder, tokenizer_run, tmp_path):  # noqa: F811
    overrides = SMALL if stage != "length" else [o for o in SMALL if not o.startswith("model.")]
    out = tmp_path / stage
    args = ["train", stage, "--tokenizer", str(tokenizer_run), "--data", str(tiny_folder),
            "--out", str(out), f"text.cache_dir={tmp_path / 'cache'}", *overrides]  # fmt: skip
    assert main(args) == 0
    ckpt = load_checkpoint(out / "last", stage=stage)
    # the stage loads the run the way load_checkpoint resolves it (best/, else last/)
    assert ckpt.meta["parents"]["tokenizer"]["sha256"] == load_checkpoint(tokenizer_run).sha256
    assert ckpt.meta["parents"]["text_encoder"]["name"] == "minilm"
    metrics = ckpt.meta["metrics"]
    assert "val/ce" in metrics and ("val/acc" in metrics)
    tok = load_tokenizer(tokenizer_run)
    model = load_generator(out, tokenizer=tok, text_encoder=load_text_encoder("minilm"))
    if stage == "generator":
        cond = torch.zeros(2, 384)
        tokens = model.generate(cond, torch.tensor([40, 60]), steps=4,
                                generator=torch.Generator().manual_seed(0))  # fmt: skip
        assert tokens.shape == (2, tok.config.num_tokens)
        assert int(tokens.max()) < tok.config.num_codes
        decoded = tok.decode_tokens(tokens, torch.tensor([40, 60]))
        assert decoded.shape == (2, 60, 263)


def test_generator_refuses_another_tokenizer(tiny_folder, tokenizer_run, tmp_path):  # noqa: F811
    out = tmp_path / "gen"
    assert main(["train", "generator", "--tokenizer", str(tokenizer_run), "--data",
                 str(tiny_folder), "--out", str(out), f"text.cache_dir={tmp_path / 'cache'}",
                 *SMALL]) == 0  # fmt: skip
    other = load_tokenizer(_tokenizer(tiny_folder, tmp_path / "other_tok", seed=5))
    with pytest.raises(CheckpointError, match="trained with tokenizer"):
        load_generator(out, tokenizer=other)


def test_generator_needs_a_tokenizer(tiny_folder, tmp_path):  # noqa: F811
    assert main(["train", "generator", "--data", str(tiny_folder), "--out", str(tmp_path / "g"),
                 *SMALL]) == 2  # fmt: skip
