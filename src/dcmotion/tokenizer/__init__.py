"""The motion tokenizers: encoder/decoder backbone, the codebook quantiser, and the DC-VAE family.

`quantizer` holds the codebook (nearest-code assignment, EMA learning, dead-code reset, residual
levels); the tokenizers decide how gradients flow through it and what the decoder sees.
"""
