"""Text encoders (MiniLM by default, CLIP when the user has its weights) and the feature cache.

`load_text_encoder(name, path, device)` gives a frozen `TextEncoder` whose `encode(texts)` returns
`TextFeatures` (pooled (B, C), tokens (B, L, C'), mask (B, L)); `TextFeatureCache` gives the same
from disk for captions seen before. Importing this package does not import transformers: it is
loaded when an encoder is.
"""

from dcmotion.text.cache import TextCacheError, TextFeatureCache
from dcmotion.text.encoders import (
    DEFAULT_CLIP,
    TEXT_ENCODERS,
    CLIPEncoder,
    MiniLMEncoder,
    TextEncoder,
    TextEncoderMismatch,
    TextFeatures,
    TextTruncatedWarning,
    check_texts,
    identity_hash,
    load_text_encoder,
)

__all__ = [
    "TextEncoder",
    "TextFeatures",
    "MiniLMEncoder",
    "CLIPEncoder",
    "load_text_encoder",
    "TEXT_ENCODERS",
    "DEFAULT_CLIP",
    "TextFeatureCache",
    "TextCacheError",
    "TextEncoderMismatch",
    "TextTruncatedWarning",
    "check_texts",
    "identity_hash",
]
