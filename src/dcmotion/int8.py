"""int8 weights for sampling on a CPU: a copy of a network whose linear layers store int8 weights.

`int8_copy(module)` converts every linear layer (weight-only quantization, as gpt-fast and
torchao's `int8_weight_only` do for language models):

    weights     W (out, in) -> W_q int8, one scale per output row: s_o = max_i |W_oi| / 127
                rounded up to bfloat16, W ~ s * W_q (symmetric, no zero point; rounding error
                at most s_o / 2)
    product     y = (x W_q^T) * s + b, x rounded to bfloat16 for the product (torch's CPU
                kernel `torch._weight_int8pack_mm`, vectorised for bfloat16 inputs), y and the
                bias in float32

Nothing is calibrated and the activations keep a float format, so BERT-like text encoders,
whose activations have outlying channels that per-tensor int8 activations round badly, stay
close to float32 (MiniLM's pooled vectors: cosine above 0.998 to float32's). At the sizes here
a sampling step multiplies two rows by a few hundred kilobytes of weights and is bound by
moving them; int8 weights are a quarter of float32's bytes (docs/performance.md has the speed
and the protocol's metrics).

What is converted: every `nn.Linear`, and the input projection of every `nn.MultiheadAttention`
(`in_projection`). torch's own attention and transformer-layer forwards read the float weights,
so only code that projects through `in_projection` and calls the layers as modules runs in int8:
dcmotion's generators in eval mode and Hugging Face BERT encoders. The copy is for inference
only: its int8 weights are not parameters and are not in its state dict.
"""

from __future__ import annotations

import copy
import functools

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["Int8Linear", "int8_available", "int8_copy", "in_projection"]

#: Largest |int8 weight|: symmetric, so -128 is never used.
LEVELS = 127
#: Input widths must be multiples of this: torch's CPU kernel reads the inputs in blocks and has
#: no tail for a remainder (widths that are not multiples of 16 give wrong sums or crash on
#: AVX-512); layers of other widths stay float in `int8_copy`.
WIDTH_MULTIPLE = 32


@functools.cache
def int8_available() -> bool:
    """True where this torch has the int8-weight CPU product (`torch._weight_int8pack_mm`) and
    it gives a known answer on this CPU (checked once per process)."""
    if not hasattr(torch, "_weight_int8pack_mm"):
        return False
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, WIDTH_MULTIPLE, generator=g).bfloat16()
    w = torch.randint(-LEVELS, LEVELS + 1, (5, WIDTH_MULTIPLE), generator=g, dtype=torch.int8)
    scale = torch.rand(5, generator=g).bfloat16()
    try:
        y = torch._weight_int8pack_mm(x, w, scale).float()
    except RuntimeError:
        return False
    exact = x.float() @ (w.float() * scale.float()[:, None]).T
    return bool((y - exact).abs().max() <= 2**-7 * exact.abs().max())


class Int8Linear(nn.Module):
    """`nn.Linear` with int8 weights (module docstring): x (..., in) -> (..., out) in x's dtype.

    Built from a float weight (out, in) and bias (out,) or None.
    """

    def __init__(self, weight: Tensor, bias: Tensor | None = None) -> None:
        super().__init__()
        if not int8_available():
            raise RuntimeError(
                f"int8 weights need torch._weight_int8pack_mm, which torch {torch.__version__} "
                "does not have"
            )
        w = weight.detach().float()
        self.out_features, self.in_features = w.shape
        if self.in_features % WIDTH_MULTIPLE:
            raise ValueError(
                f"int8 weights need an input width that is a multiple of {WIDTH_MULTIPLE}, "
                f"got {self.in_features}"
            )
        scale = (w.abs().amax(dim=1) / LEVELS).clamp(min=torch.finfo(torch.bfloat16).tiny)
        # the kernel takes bfloat16 scales: the nearest one at or above s, so |W / s| <= 127
        rounded = scale.to(torch.bfloat16)
        low = rounded.float() < scale
        rounded[low] = torch.nextafter(rounded[low], torch.tensor(torch.inf, dtype=torch.bfloat16))
        q = torch.round(w / rounded.float()[:, None]).to(torch.int8)
        self.register_buffer("weight_int8", q.contiguous(), False)
        self.register_buffer("scale", rounded, False)
        self.register_buffer(
            "bias", None if bias is None else bias.detach().float().contiguous(), False
        )

    @classmethod
    def from_linear(cls, linear: nn.Linear) -> Int8Linear:
        return cls(linear.weight, linear.bias)

    def dequantized_weight(self) -> Tensor:
        """The weight this layer multiplies by, (out, in) float32: W_q * s."""
        return self.weight_int8.float() * self.scale.float()[:, None]

    def forward(self, x: Tensor) -> Tensor:
        shape = x.shape
        if shape[-1] != self.in_features:
            raise ValueError(f"expected (..., {self.in_features}) inputs, got {tuple(shape)}")
        rows = x.reshape(-1, self.in_features).to(torch.bfloat16)
        y = torch._weight_int8pack_mm(rows, self.weight_int8, self.scale)
        # float32 bias + bfloat16 product: one operation, computed and returned in float32
        y = y.float() if self.bias is None else torch.add(self.bias, y)
        if x.dtype != torch.float32:
            y = y.to(x.dtype)
        return y if len(shape) == 2 else y.view(*shape[:-1], self.out_features)

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}"


class _Int8InProjection(nn.Module):
    """The int8 input projections of one `nn.MultiheadAttention`: queries, keys and values
    together (self-attention), queries alone and keys with values (cross-attention)."""

    def __init__(self, attn: nn.MultiheadAttention) -> None:
        super().__init__()
        w, b, dim = attn.in_proj_weight, attn.in_proj_bias, attn.embed_dim
        self.qkv = Int8Linear(w, b)
        self.q = Int8Linear(w[:dim], None if b is None else b[:dim])
        self.kv = Int8Linear(w[dim:], None if b is None else b[dim:])


def in_projection(attn: nn.MultiheadAttention, x: Tensor, part: str = "qkv") -> Tensor:
    """x (..., d) projected by `attn`'s input weights: part "qkv" -> (..., 3d) [queries, keys,
    values], "q" -> (..., d), "kv" -> (..., 2d); with int8 weights where `int8_copy` converted
    `attn`."""
    int8 = getattr(attn, "int8_in_proj", None)
    if int8 is not None:
        return getattr(int8, part)(x)
    weight, bias, dim = attn.in_proj_weight, attn.in_proj_bias, attn.embed_dim
    if part == "qkv":
        return F.linear(x, weight, bias)
    rows = slice(0, dim) if part == "q" else slice(dim, None)
    return F.linear(x, weight[rows], None if bias is None else bias[rows])


def int8_copy(module: nn.Module) -> nn.Module:
    """A copy of `module` in eval mode whose `nn.Linear` layers are `Int8Linear` and whose
    `nn.MultiheadAttention` layers carry int8 input projections (`in_projection`), where their
    input width is a multiple of `WIDTH_MULTIPLE` (others stay float); the other parameters
    (embeddings, norms, positions) are shared with `module`, which is unchanged."""
    memo = {id(p): p for p in module.parameters()}  # share the float tensors, copy the modules
    memo.update({id(b): b for b in module.buffers()})
    out = copy.deepcopy(module, memo).eval()
    for parent in list(out.modules()):
        if isinstance(parent, nn.MultiheadAttention) and _convertible(parent.embed_dim):
            parent.int8_in_proj = _Int8InProjection(parent)
        for name, child in list(parent.named_children()):
            if isinstance(child, nn.Linear) and _convertible(child.in_features):
                setattr(parent, name, Int8Linear.from_linear(child))
    return out


def _convertible(width: int) -> bool:
    return width % WIDTH_MULTIPLE == 0
