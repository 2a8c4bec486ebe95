"""The T2M evaluator modules, loading the official checkpoint layout, and the word front end.

The released finest.tar is not available here, so a random checkpoint with its structure
(TextMotionMatchTrainer.save: three state dicts, two Adam states, epoch, iter) stands in for it.
"""

from __future__ import annotations

import pathlib
import pickle

import numpy as np
import pytest
import torch

from dcmotion.evaluation.models import (
    CHECKPOINT_FILE,
    Evaluator,
    EvaluatorCheckpointError,
    EvaluatorConfig,
    MotionEncoderBiGRUCo,
    MovementConvDecoder,
    MovementConvEncoder,
    TextEncoderBiGRUCo,
    load_official_evaluator,
)
from dcmotion.evaluation.words import (
    POS_ENUMERATOR,
    GloveVectorizer,
    MiniLMVectorizer,
    WordVectorFileError,
    pad_caption_tokens,
    pos_category,
    process_caption_batch,
    process_caption_tokens,
)


def n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.fixture(scope="module")
def evaluator() -> Evaluator:
    torch.manual_seed(0)
    return Evaluator().eval()


#: Small sizes for the tests of refusals: a checkpoint of official sizes is ~90 MB to write,
#: and the checks do not depend on the sizes.
SMALL = dict(
    dim_text_hidden=16,
    dim_coemb_hidden=8,
    dim_motion_hidden=16,
    dim_movement_enc_hidden=16,
    dim_movement_latent=16,
)


@pytest.fixture(scope="module")
def small() -> Evaluator:
    torch.manual_seed(0)
    return Evaluator(EvaluatorConfig(**SMALL)).eval()


def official_checkpoint(ev: Evaluator, epoch: int = 7) -> dict:
    """A dict shaped like T2M's TextMotionMatchTrainer.save writes."""
    opt_text = torch.optim.Adam(ev.text_encoder.parameters(), lr=1e-4)
    opt_motion = torch.optim.Adam(ev.motion_encoder.parameters(), lr=1e-4)
    return {
        "text_encoder": ev.text_encoder.state_dict(),
        "motion_encoder": ev.motion_encoder.state_dict(),
        "movement_encoder": ev.movement_encoder.state_dict(),
        "opt_text_encoder": opt_text.state_dict(),
        "opt_motion_encoder": opt_motion.state_dict(),
        "epoch": epoch,
        "iter": 1234,
    }


def write_layout(
    root: pathlib.Path,
    checkpoint: dict,
    dataset: str = "t2m",
    stats: tuple[np.ndarray, np.ndarray] | None = None,
) -> pathlib.Path:
    folder = root / "checkpoints" / dataset
    (folder / CHECKPOINT_FILE).parent.mkdir(parents=True)
    torch.save(checkpoint, folder / CHECKPOINT_FILE)
    if stats is not None:
        meta = folder / ("Comp_v6_KLD01" if dataset == "t2m" else "Comp_v6_KLD005") / "meta"
        meta.mkdir(parents=True)
        np.save(meta / "mean.npy", stats[0])
        np.save(meta / "std.npy", stats[1])
    return folder


def random_text(batch: int, lengths: list[int], dim_word: int = 300):
    g = torch.Generator().manual_seed(1)
    words = torch.randn(batch, 22, dim_word, generator=g)
    pos = torch.nn.functional.one_hot(torch.randint(0, 15, (batch, 22), generator=g), 15).float()
    return words, pos, torch.tensor(lengths)


def random_motion(batch: int, frames: int, dim: int = 263):
    return torch.randn(batch, frames, dim, generator=torch.Generator().manual_seed(2))


# -- architecture --------------------------------------------------------------------------


def test_official_sizes_give_the_official_parameter_counts():
    assert n_params(TextEncoderBiGRUCo()) == 4_100_288
    assert n_params(MotionEncoderBiGRUCo()) == 15_747_584
    assert n_params(MovementConvEncoder()) == 1_842_688  # t2m: 259 input features
    assert n_params(Evaluator(EvaluatorConfig("kit")).movement_encoder) == 1_818_112  # 247


def test_parameter_names_are_t2ms(evaluator):
    gru = {
        f"gru.{w}_{kind}_l0{rev}"
        for w in ("weight", "bias")
        for kind in ("ih", "hh")
        for rev in ("", "_reverse")
    }
    head = {f"output_net.{i}.{p}" for i in (0, 1, 3) for p in ("weight", "bias")}
    common = gru | head | {"hidden", "input_emb.weight", "input_emb.bias"}
    assert set(evaluator.text_encoder.state_dict()) == common | {"pos_emb.weight", "pos_emb.bias"}
    assert set(evaluator.motion_encoder.state_dict()) == common
    assert set(evaluator.movement_encoder.state_dict()) == {
        f"{m}.{p}" for m in ("main.0", "main.3", "out_net") for p in ("weight", "bias")
    }
    assert evaluator.text_encoder.hidden.shape == (2, 1, 512)
    assert evaluator.motion_encoder.hidden.shape == (2, 1, 1024)


def test_movement_autoencoder_shapes():
    codes = MovementConvEncoder()(torch.randn(2, 196, 259))
    assert codes.shape == (2, 49, 512)  # one code per 4 frames
    assert MovementConvDecoder()(codes).shape == (2, 196, 263)  # decodes contacts too


def test_config_sizes_and_validation():
    assert (EvaluatorConfig().dim_pose, EvaluatorConfig().dim_movement_input) == (263, 259)
    kit = EvaluatorConfig("kit")
    assert (kit.dim_pose, kit.dim_movement_input) == (251, 247)
    with pytest.raises(ValueError, match="unknown skeleton"):
        EvaluatorConfig("humanact12")
    with pytest.raises(ValueError, match="dim_word"):
        EvaluatorConfig(dim_word=0)


# -- embeddings ------------------------------------------------------------------------------


def test_embedding_shapes(evaluator):
    with torch.no_grad():
        assert evaluator.embed_text(*random_text(3, [22, 5, 9])).shape == (3, 512)
        assert evaluator.embed_motion(random_motion(3, 40), [40, 24, 31]).shape == (3, 512)


def test_permuting_the_batch_permutes_the_embeddings(evaluator):
    """Unlike T2M's get_co_embeddings (sorted by motion length), rows follow the input order."""
    words, pos, cap_lens = random_text(4, [7, 22, 3, 12])
    motion, lengths = random_motion(4, 40), torch.tensor([24, 40, 32, 28])
    perm = torch.tensor([2, 0, 3, 1])
    with torch.no_grad():
        text = evaluator.embed_text(words, pos, cap_lens)
        mot = evaluator.embed_motion(motion, lengths)
        text_p = evaluator.embed_text(words[perm], pos[perm], cap_lens[perm])
        mot_p = evaluator.embed_motion(motion[perm], lengths[perm])
        single = evaluator.embed_motion(motion[1:2], lengths[1:2])
    torch.testing.assert_close(text_p, text[perm], rtol=0, atol=1e-5)
    torch.testing.assert_close(mot_p, mot[perm], rtol=0, atol=1e-5)
    torch.testing.assert_close(single, mot[1:2], rtol=0, atol=1e-5)  # alone = in a batch


def test_frames_past_the_length_do_not_change_the_motion_embedding(evaluator):
    motion, lengths = random_motion(2, 40), torch.tensor([28, 33])
    noisy = motion.clone()
    noisy[0, 28:] = 100.0
    noisy[1, 33:] = float("nan")
    with torch.no_grad():
        clean = evaluator.embed_motion(motion, lengths)
        assert torch.equal(evaluator.embed_motion(noisy, lengths), clean)
        inside = motion.clone()
        inside[0, 27] += 1.0  # the last valid frame does count
        assert not torch.allclose(evaluator.embed_motion(inside, lengths)[0], clean[0])


def test_zeroing_reproduces_t2m_on_zero_padded_input(evaluator):
    """T2M feeds the padded tensor as it is; its loaders pad with zeros after normalisation."""
    motion, lengths = random_motion(2, 40), torch.tensor([24, 36])
    motion[0, 24:], motion[1, 36:] = 0.0, 0.0
    ev = evaluator
    with torch.no_grad():
        movements = ev.movement_encoder(motion[..., :259])
        t2m = ev.motion_encoder(movements, lengths // 4)
        torch.testing.assert_close(ev.embed_motion(motion, lengths), t2m, rtol=0, atol=1e-6)
        # why the zeroing matters: T2M's codes see up to 3 frames past a multiple-of-4 length
        for frame, changes in ((26, True), (27, False)):
            padded = motion.clone()
            padded[0, frame] = 1.0
            out = ev.motion_encoder(ev.movement_encoder(padded[..., :259]), lengths // 4)
            assert changes != torch.allclose(out[0], t2m[0])


def test_words_past_the_caption_length_are_not_read(evaluator):
    words, pos, cap_lens = random_text(2, [6, 11])
    other_words, other_pos = words.clone(), pos.clone()
    other_words[0, 6:], other_pos[1, 11:] = 5.0, 0.0
    with torch.no_grad():
        assert torch.equal(
            evaluator.embed_text(other_words, other_pos, cap_lens),
            evaluator.embed_text(words, pos, cap_lens),
        )


def test_bad_inputs_are_refused(evaluator):
    with pytest.raises(ValueError, match=r"lengths must lie in \[4, 40\]"):
        evaluator.embed_motion(random_motion(2, 40), [3, 40])
    with pytest.raises(ValueError, match=r"lengths must lie in \[4, 40\]"):
        evaluator.embed_motion(random_motion(2, 40), [41, 40])
    with pytest.raises(ValueError, match=r"\(B, T, 263\)"):
        evaluator.embed_motion(random_motion(2, 40, dim=251), [40, 40])
    with pytest.raises(ValueError, match=r"cap_lens must lie in \[1, 22\]"):
        evaluator.embed_text(*random_text(2, [0, 5]))
    words, pos, _ = random_text(2, [5, 5])
    with pytest.raises(ValueError, match="pos_onehot"):
        evaluator.embed_text(words, pos[..., :14], [5, 5])


# -- loading the official layout ------------------------------------------------------------


def test_official_layout_loads_and_gives_the_same_embeddings(evaluator, tmp_path):
    mean = np.random.default_rng(0).normal(size=263).astype(np.float32)
    std = np.full(263, 0.5, dtype=np.float32)
    folder = write_layout(tmp_path, official_checkpoint(evaluator), stats=(mean, std))
    loaded = load_official_evaluator(folder)
    assert not loaded.training and not any(p.requires_grad for p in loaded.parameters())
    assert loaded.source["epoch"] == 7 and loaded.source["checkpoint"].endswith("finest.tar")
    np.testing.assert_array_equal(loaded.normalizer.mean, mean)
    np.testing.assert_array_equal(loaded.normalizer.effective_std, std)  # no feat_bias on top
    text_in, motion_in = random_text(3, [22, 4, 10]), (random_motion(3, 32), [32, 17, 8])
    with torch.no_grad():
        assert torch.equal(loaded.embed_text(*text_in), evaluator.embed_text(*text_in))
        assert torch.equal(loaded.embed_motion(*motion_in), evaluator.embed_motion(*motion_in))
    # the parent `checkpoints/` works too; without meta files there is no normalizer
    (folder / "Comp_v6_KLD01" / "meta" / "mean.npy").unlink()
    (folder / "Comp_v6_KLD01" / "meta" / "std.npy").unlink()
    assert load_official_evaluator(folder.parent, "t2m").normalizer is None


def test_kit_layout_uses_its_own_sizes_and_stats_folder(tmp_path):
    kit = Evaluator(EvaluatorConfig("kit", **SMALL))
    stats = (np.zeros(251, np.float32), np.ones(251, np.float32))
    folder = write_layout(tmp_path, official_checkpoint(kit), "kit", stats)
    loaded = load_official_evaluator(folder, "kit", config=EvaluatorConfig("kit", **SMALL))
    assert loaded.config.dim_pose == 251 and loaded.source["stats"].endswith("Comp_v6_KLD005/meta")
    with pytest.raises(EvaluatorCheckpointError) as err:  # a kit checkpoint is not a t2m one
        load_official_evaluator(folder, "t2m", config=EvaluatorConfig(**SMALL))
    assert "movement_encoder.main.0.weight has shape (16, 247, 4), the model (16, 259, 4)" in str(
        err.value
    )


def test_wrong_keys_are_refused_naming_file_and_keys(small, tmp_path):
    checkpoint = official_checkpoint(small)
    checkpoint["text_encoder"] = dict(checkpoint["text_encoder"])
    checkpoint["text_encoder"]["pos_embedding.weight"] = checkpoint["text_encoder"].pop(
        "pos_emb.weight"
    )
    folder = write_layout(tmp_path, checkpoint)
    with pytest.raises(EvaluatorCheckpointError) as err:
        load_official_evaluator(folder, config=small.config)
    message = str(err.value)
    assert str(folder / CHECKPOINT_FILE) in message
    assert "missing text_encoder.pos_emb.weight" in message
    assert "unexpected text_encoder.pos_embedding.weight" in message
    with pytest.raises(EvaluatorCheckpointError, match=r"output_net.3.weight has shape \(8, 16\)"):
        load_official_evaluator(folder, config=EvaluatorConfig())  # official sizes: all differ


def test_missing_parts_and_unreadable_files_are_refused(small, tmp_path):
    checkpoint = official_checkpoint(small)
    del checkpoint["movement_encoder"]
    folder = write_layout(tmp_path, checkpoint)
    with pytest.raises(EvaluatorCheckpointError, match=r"missing keys \['movement_encoder'\]"):
        load_official_evaluator(folder, config=small.config)
    with pytest.raises(FileNotFoundError, match="text_mot_match/model/finest.tar"):
        load_official_evaluator(tmp_path / "nowhere")
    path = folder / CHECKPOINT_FILE
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(EvaluatorCheckpointError, match="not a torch checkpoint"):
        load_official_evaluator(folder, config=small.config)
    torch.save(official_checkpoint(small), path)
    path.write_bytes(path.read_bytes()[:5000])  # truncated
    with pytest.raises(EvaluatorCheckpointError, match="not a readable torch checkpoint"):
        load_official_evaluator(folder, config=small.config)


def test_bad_statistics_are_refused(small, tmp_path):
    stats = (np.zeros(251, np.float32), np.ones(251, np.float32))  # kit-sized, t2m evaluator
    folder = write_layout(tmp_path, official_checkpoint(small), stats=stats)
    with pytest.raises(EvaluatorCheckpointError, match="Comp_v6_KLD01/meta.*shape"):
        load_official_evaluator(folder, config=small.config)


def test_pickled_objects_need_allow_pickle(small, tmp_path):
    checkpoint = official_checkpoint(small)
    checkpoint["opt"] = pathlib.PurePosixPath("checkpoints/t2m")  # not a tensor or container
    folder = write_layout(tmp_path, checkpoint)
    with pytest.raises(EvaluatorCheckpointError, match="PurePosixPath.*allow_pickle=True"):
        load_official_evaluator(folder, config=small.config)
    with pytest.warns(UserWarning, match="weights_only=False"):
        loaded = load_official_evaluator(folder, config=small.config, allow_pickle=True)
    assert loaded.source["epoch"] == 7


# -- words -------------------------------------------------------------------------------------


@pytest.fixture
def glove(tmp_path) -> GloveVectorizer:
    """Tiny files in T2M's format: words list, word -> row dict, (V, D) vectors."""
    words = ["sos", "eos", "unk", "a", "man", "kick", "with", "his", "left", "leg", "walk"]
    vectors = np.arange(len(words) * 4, dtype=np.float64).reshape(len(words), 4)
    np.save(tmp_path / "our_vab_data.npy", vectors)
    (tmp_path / "our_vab_words.pkl").write_bytes(pickle.dumps(words))
    (tmp_path / "our_vab_idx.pkl").write_bytes(pickle.dumps({w: i for i, w in enumerate(words)}))
    return GloveVectorizer(tmp_path)


def category(one_hot: np.ndarray) -> str:
    return list(POS_ENUMERATOR)[int(one_hot.argmax())]


def test_pos_enumerator_is_t2ms():
    assert list(POS_ENUMERATOR) == [
        "VERB",
        "NOUN",
        "DET",
        "ADP",
        "NUM",
        "AUX",
        "PRON",
        "ADJ",
        "ADV",
        "Loc_VIP",
        "Body_VIP",
        "Obj_VIP",
        "Act_VIP",
        "Desc_VIP",
        "OTHER",
    ]
    assert list(POS_ENUMERATOR.values()) == list(range(15))


def test_pos_rules():
    assert pos_category("left", "VERB") == "Loc_VIP"
    assert pos_category("feet", "NOUN") == "Body_VIP"
    assert pos_category("ball", "NOUN") == "Obj_VIP"
    assert pos_category("jump", "VERB") == "Act_VIP"
    assert pos_category("slowly", "ADV") == "Desc_VIP"
    assert pos_category("person", "NOUN") == "NOUN"
    assert pos_category("john", "PROPN") == "OTHER"  # not one of the nine tags


def test_glove_vectorizer_reads_t2m_files(glove):
    vec, pos = glove["kick/VERB"]
    assert vec.dtype == np.float32 and vec.tolist() == [20, 21, 22, 23]
    assert pos.dtype == np.float32 and pos.sum() == 1 and category(pos) == "Act_VIP"
    assert category(glove["left", "ADJ"][1]) == "Loc_VIP"
    assert category(glove["man", "NOUN"][1]) == "NOUN"
    vec, pos = glove["zebra/NOUN"]  # out of vocabulary: the unk vector, OTHER
    assert vec.tolist() == glove.vector("unk").tolist() and category(pos) == "OTHER"
    assert len(glove) == 11 and glove.dim == 4 and "walk" in glove and "zebra" not in glove


def test_caption_tokens_are_framed_and_padded_like_text2motiondatasetv2(glove):
    tokens = "a/DET man/NOUN kick/VERB with/ADP his/PRON left/ADJ leg/NOUN".split()
    padded, length = pad_caption_tokens(tokens)
    assert length == 9 and len(padded) == 22
    assert padded[0] == "sos/OTHER" and padded[8] == "eos/OTHER"
    assert padded[9:] == ["unk/OTHER"] * 13
    item = process_caption_tokens(tokens, glove)
    assert item.word_embs.shape == (22, 4) and item.pos_onehot.shape == (22, 15)
    assert item.length == 9
    assert [category(p) for p in item.pos_onehot[:9]] == [
        "OTHER",
        "DET",
        "NOUN",
        "Act_VIP",
        "ADP",
        "PRON",
        "Loc_VIP",
        "Body_VIP",
        "OTHER",
    ]
    np.testing.assert_array_equal(item.word_embs[0], glove.vector("sos"))
    np.testing.assert_array_equal(item.word_embs[21], glove.vector("unk"))
    long_padded, long_length = pad_caption_tokens(tokens * 4)  # 28 tokens: first 20 kept
    assert long_length == 22 and long_padded[1:21] == (tokens * 4)[:20]
    assert long_padded[21] == "eos/OTHER"


def test_caption_batch_feeds_the_text_encoder(glove):
    batch = process_caption_batch([["walk/VERB"], ["a/DET", "man/NOUN", "walk/VERB"]], glove)
    assert batch.word_embs.shape == (2, 22, 4) and batch.lengths.tolist() == [3, 5]
    ev = Evaluator(EvaluatorConfig(dim_word=4)).eval()
    with torch.no_grad():
        assert ev.embed_text(*batch).shape == (2, 512)


def test_glove_files_missing_or_malformed_are_named(glove, tmp_path):
    with pytest.raises(WordVectorFileError, match="no such folder"):
        GloveVectorizer(tmp_path / "glove")
    with pytest.raises(WordVectorFileError, match="other_data.npy: no such file"):
        GloveVectorizer(tmp_path, prefix="other")
    idx = tmp_path / "our_vab_idx.pkl"
    idx.write_bytes(pickle.dumps({"sos": 0}))
    with pytest.raises(WordVectorFileError, match="our_vab_idx.pkl: 10 words .* have no index"):
        GloveVectorizer(tmp_path)
    idx.write_bytes(pickle.dumps(pathlib.PurePosixPath("x")))  # needs an import: refused
    with pytest.raises(WordVectorFileError, match="our_vab_idx.pkl: not a readable word pickle"):
        GloveVectorizer(tmp_path)
    (tmp_path / "our_vab_words.pkl").write_bytes(pickle.dumps(["a", "b"]))
    idx.write_bytes(pickle.dumps({"a": 0, "b": 1}))
    with pytest.raises(WordVectorFileError, match=r"special words \['sos', 'eos', 'unk'\]"):
        GloveVectorizer(tmp_path)
    with pytest.raises(ValueError, match="not of the form word/POS"):
        glove["walk"]


@pytest.fixture(scope="module")
def minilm() -> MiniLMVectorizer:
    return MiniLMVectorizer.load()


def test_minilm_vectors_are_mean_wordpiece_embeddings(minilm):
    vec, pos = minilm["counterclockwise/ADV"]
    assert vec.shape == (384,) and np.isfinite(vec).all() and category(pos) == "Loc_VIP"
    ids = minilm.tokenizer("counterclockwise", add_special_tokens=False)["input_ids"]
    assert len(ids) > 1  # several pieces, averaged
    np.testing.assert_allclose(vec, minilm.table[ids].mean(0), rtol=0, atol=1e-7)
    np.testing.assert_array_equal(minilm["walk/VERB"][0], minilm["walk/NOUN"][0])
    np.testing.assert_array_equal(minilm.vector("sos"), minilm.table[minilm.tokenizer.cls_token_id])
    vec, pos = minilm["\U0001f600/X"]  # all [UNK]: out of vocabulary
    np.testing.assert_array_equal(vec, minilm.vector("unk"))
    assert category(pos) == "OTHER"


def test_minilm_vectors_feed_a_384_d_evaluator(minilm):
    batch = process_caption_batch([["a/DET", "man/NOUN", "jump/VERB"]], minilm)
    assert batch.word_embs.shape == (1, 22, 384) and torch.isfinite(batch.word_embs).all()
    ev = Evaluator(EvaluatorConfig(dim_word=384)).eval()
    with torch.no_grad():
        assert ev.embed_text(*batch).shape == (1, 512)
