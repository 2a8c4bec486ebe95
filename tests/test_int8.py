"""int8 weights (`dcmotion.int8`): the product each layer computes, copies that leave the
original alone, generators and the text encoder close to float32, and `precision="int8"` in the
pipeline and the CLI (deterministic, batched = one at a time, lengths from the float32 estimator).
"""

from __future__ import annotations

import json

import pytest
import torch

from dcmotion.generators import (
    AutoregressiveGenerator,
    AutoregressiveGeneratorConfig,
    MaskedGeneratorConfig,
    MaskedStructuralGenerator,
)
from dcmotion.int8 import LEVELS, WIDTH_MULTIPLE, Int8Linear, int8_available, int8_copy

pytestmark = [
    pytest.mark.usefixtures("one_thread"),
    pytest.mark.skipif(not int8_available(), reason="torch has no int8-weight kernel"),
]

SIZES = dict(
    num_codes=16, num_tokens=12, cond_dim=32, d_model=32, num_layers=2, num_heads=2,
    ff_size=64, dropout=0.0,
)  # fmt: skip


def test_a_layer_multiplies_by_its_rounded_weights():
    g = torch.Generator().manual_seed(0)
    weight = torch.randn(24, 64, generator=g)
    bias = torch.randn(24, generator=g)
    x = torch.randn(3, 5, 64, generator=g)
    layer = Int8Linear(weight, bias)
    # every row is scaled to its own largest weight (126 or 127 after the scale's rounding up)
    assert layer.weight_int8.dtype == torch.int8
    assert (layer.weight_int8.abs().amax(dim=1) >= LEVELS - 1).all()
    rounded = layer.dequantized_weight()
    scale = layer.scale.float()
    assert ((rounded - weight).abs() <= scale[:, None] / 2 * (1 + 1e-6)).all()

    y = layer(x)
    assert y.shape == (3, 5, 24) and y.dtype == torch.float32
    # the product of the bfloat16-rounded input with the rounded weights, in bfloat16's precision
    exact = x.bfloat16().float() @ rounded.T + bias
    assert (y - exact).abs().max() <= 2**-7 * exact.abs().max()
    # and within the weights' rounding bound of the float layer: sum_i |x_i| s_o / 2 (+ input)
    float_y = torch.nn.functional.linear(x, weight, bias)
    bound = x.abs().sum(-1, keepdim=True) * scale / 2 + 2**-7 * float_y.abs().max()
    assert ((y - float_y).abs() <= bound).all()
    # other float inputs come back in their own dtype; no bias; wrong width named
    assert layer(x.bfloat16()).dtype == torch.bfloat16
    no_bias = Int8Linear(weight)
    assert torch.allclose(no_bias(x) + bias, y, atol=1e-5)
    with pytest.raises(ValueError, match=r"expected \(\.\.\., 64\) inputs, got \(2, 63\)"):
        layer(torch.zeros(2, 63))
    # torch's kernel has no tail for widths that are not whole blocks: refused, not run
    with pytest.raises(ValueError, match=f"multiple of {WIDTH_MULTIPLE}, got 40"):
        Int8Linear(torch.randn(8, 40))


def test_the_copy_is_converted_and_the_original_is_not():
    torch.manual_seed(0)
    model = AutoregressiveGenerator(AutoregressiveGeneratorConfig(**SIZES)).eval()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    copy = int8_copy(model)
    linears = [m for m in model.modules() if isinstance(m, torch.nn.Linear)]
    assert linears and not any(isinstance(m, Int8Linear) for m in model.modules())
    assert not any(type(m) is torch.nn.Linear for m in copy.modules())
    assert sum(isinstance(m, Int8Linear) for m in copy.modules()) >= len(linears)
    # the float tensors that are not converted are shared, not copied
    assert copy.token_embedding.weight is model.token_embedding.weight
    after = model.state_dict()
    assert before.keys() == after.keys()
    assert all(torch.equal(before[k], after[k]) for k in before)
    # no int8 weights in the copy's state dict: it is for inference, not for saving
    assert not any("int8" in k for k in copy.state_dict())


def _model(kind: str, cross_attention: bool):
    torch.manual_seed(0)
    extra = dict(cross_attention=True, word_dim=32) if cross_attention else {}
    if kind == "ar":
        return AutoregressiveGenerator(AutoregressiveGeneratorConfig(**SIZES, **extra)).eval()
    return MaskedStructuralGenerator(MaskedGeneratorConfig(**SIZES, **extra)).eval()


@pytest.mark.parametrize("cross_attention", [False, True])
@pytest.mark.parametrize("kind", ["ar", "masked"])
def test_int8_generators_give_the_float_logits_closely_and_sample(kind, cross_attention):
    model = _model(kind, cross_attention)
    fast = int8_copy(model)
    g = torch.Generator().manual_seed(1)
    cond = torch.randn(3, 32, generator=g)
    lengths = torch.tensor([20, 32, 48])
    tokens = torch.randint(0, 16, (3, 12), generator=g)
    words = {}
    if cross_attention:
        words = dict(
            words=torch.randn(3, 4, 32, generator=g),
            word_mask=torch.tensor([[1, 1, 1, 1], [1, 1, 0, 0], [1, 0, 0, 0]], dtype=torch.bool),
        )
    if kind == "ar":  # the prefix y_1..y_{N-1}
        tokens = tokens[:, :-1]
    with torch.no_grad():
        ref = model.logits(tokens, cond, lengths, guidance=2.0, **words)
        got = fast.logits(tokens, cond, lengths, guidance=2.0, **words)
    assert got.shape == ref.shape
    assert (got - ref).norm() <= 0.03 * ref.norm()
    out = fast.generate(
        cond, lengths, guidance=2.0, generator=torch.Generator().manual_seed(2), **words
    )
    assert out.shape == (3, 12) and out.min() >= 0 and out.max() < 16
    again = fast.generate(
        cond, lengths, guidance=2.0, generator=torch.Generator().manual_seed(2), **words
    )
    assert torch.equal(out, again)


def test_the_int8_key_value_cache_gives_the_int8_forward_pass():
    """The left-to-right sampler's cached steps and the full causal pass of the int8 copy read
    the same int8 weights: the same rows up to bfloat16 rounding."""
    from dcmotion.generators.transformer import KeyValueCache

    stack = int8_copy(_model("ar", False)).transformer
    g = torch.Generator().manual_seed(5)
    x = torch.randn(2, 12, 32, generator=g)
    cond, units = torch.randn(2, 32, generator=g), torch.tensor([10, 20])
    with torch.no_grad():
        expected = stack(x, cond, units, causal=True)
        cache = KeyValueCache(capacity=14)
        rows = [stack.extend(x[:, :0], cache, cond=cond, units=units)]
        rows += [stack.extend(x[:, i : i + 1], cache) for i in range(12)]
    torch.testing.assert_close(torch.cat(rows, dim=1), expected, atol=2e-2, rtol=2e-2)


def test_the_int8_text_encoder_stays_close_and_says_so():
    from dcmotion.text import load_text_encoder

    encoder = load_text_encoder("minilm")
    fast = encoder.int8_copy()
    texts = ["a person kicks with the right leg.", "someone waves goodbye", "a man bows deeply"]
    ref, got = encoder.encode(texts), fast.encode(texts)
    cosine = torch.nn.functional.cosine_similarity(ref.pooled, got.pooled)
    assert cosine.min() > 0.998
    assert "arithmetic" not in encoder.identity()
    assert fast.identity() == {**encoder.identity(), "arithmetic": "int8"}
    assert fast.identity_hash() != encoder.identity_hash()


def test_the_int8_pipeline_is_deterministic_per_prompt(bundled_pipeline):
    pipe = bundled_pipeline
    texts = ["a person walks forward.", "a person jumps.", "a person walks forward."]
    settings = dict(seed=3, diffusion_steps=1, precision="int8")
    batch = pipe(texts, **settings)
    assert batch.settings["precision"] == "int8"
    # the lengths come from the float32 estimator: those of float32 sampling
    assert batch.lengths == pipe(texts, seed=3, diffusion_steps=1).lengths
    assert batch.tokens[0].tolist() != batch.tokens[2].tolist()  # sample 0 and sample 1
    for i, text in enumerate(texts):
        one = pipe(text, samples=[int(i == 2)], **settings)
        assert one.lengths == [batch.lengths[i]]
        assert one.tokens[0].tolist() == batch.tokens[i].tolist(), text
        torch.testing.assert_close(
            torch.from_numpy(one.joints[0]), torch.from_numpy(batch.joints[i]), atol=1e-4, rtol=0
        )
    assert pipe.int8_pipeline() is pipe.int8_pipeline()  # converted once


def test_generate_records_int8(tmp_path):
    from dcmotion.app.assets import default_model
    from dcmotion.app.cli import main

    if default_model() is None:
        pytest.skip("this installation has no bundled model (src/dcmotion/assets/model)")
    out = tmp_path / "m"
    args = ["generate", "a person waves", "-o", str(out), "--format", "none", "--frames", "40"]
    assert main([*args, "--precision", "int8", "--threads", "1"]) == 0
    record = json.loads(next(out.glob("*.json")).read_text())
    assert record["settings"]["precision"] == "int8"


def test_generate_without_the_int8_kernel_says_so_and_writes_nothing(tmp_path, monkeypatch, capsys):
    import dcmotion.int8
    from dcmotion.app.assets import default_model
    from dcmotion.app.cli import main

    if default_model() is None:
        pytest.skip("this installation has no bundled model (src/dcmotion/assets/model)")
    monkeypatch.setattr(dcmotion.int8, "int8_available", lambda: False)
    out = tmp_path / "m"
    args = ["generate", "a person waves", "-o", str(out), "--format", "none", "--frames", "40"]
    assert main([*args, "--precision", "int8", "--threads", "1"]) == 1
    assert "precision 'int8' needs torch._weight_int8pack_mm" in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())
