"""The motion tokenizers: encoder/decoder backbone, the codebook quantiser, and the DC-VAE family.

`backbone` is MLD's skip transformer encoder and decoder; `quantizer` holds the codebook
(nearest-code assignment, EMA learning, dead-code reset, residual levels); `model` is the family
behind one interface (the residual r = s (z - z_q) is computed in `Tokenizer.encode`); `stage`
trains it on the shared loop; `ablation` is the paper's Table III as configuration.
"""

from dcmotion.tokenizer.model import (
    KINDS,
    Encoding,
    Tokenizer,
    TokenizerModelConfig,
    TokenizerOutput,
)
from dcmotion.tokenizer.quantizer import ResidualVectorQuantizer, VectorQuantizer

__all__ = [
    "KINDS",
    "Encoding",
    "ResidualVectorQuantizer",
    "Tokenizer",
    "TokenizerModelConfig",
    "TokenizerOutput",
    "VectorQuantizer",
    "load_tokenizer",
]


def load_tokenizer(path, map_location: str = "cpu") -> Tokenizer:
    """A trained tokenizer from a checkpoint or run folder (see `tokenizer.stage`)."""
    from dcmotion.tokenizer.stage import load_tokenizer as _load

    return _load(path, map_location)
