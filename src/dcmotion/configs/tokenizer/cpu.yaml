# DC-VAE small enough to train on a 2-core CPU in under 20 minutes (measured in
# docs/performance.md). Same method as `paper`, smaller sizes and a short schedule, and one
# deliberate difference: temporal tokens. With `paper`'s 16 global tokens the short CPU schedule
# never learns the legs' cycle (walks glide, docs/tokenizer.md "Do the feet step?"); 49 tokens,
# each reading its own quarter-second of the clip (token_mode temporal, 4 frames per token at
# 196 frames, in normalised time so the tokens still carry no length), a decoder in which frame t
# reads only the tokens near its own (decoder_reach), and the joint term relative to the root
# learn it within 400 steps (measured there).
model:
  kind: dc
  num_tokens: 49
  token_mode: temporal
  decoder_reach: 2
  joints_space: root
  dim: 128
  num_codes: 512
  num_layers: 5
  num_heads: 4
  ff_size: 256
  dropout: 0.0  # dropout is about 40% of a CPU step (its bernoulli masks); residual dropout and noise stay
  skip: true
  max_len: 200
  ema: true
  decay: 0.99
  # a batch has 32 x 49 = 1568 tokens, about three per code and step: MoMask's threshold of 1
  # (for ~25 tokens per code and step) would reset a large part of the codebook every step
  dead_code_threshold: 0.1
  commitment_weight: 0.02
  residual_dropout: 0.1
  residual_noise: 0.1
  joints_weight: 1.0
data:
  train_split: train
  val_split: val
  max_motion_length: 196
train:
  max_steps: 1200  # the legs step from ~400 steps; time per step in docs/performance.md
  batch_size: 32
  lr: 2.0e-4
  weight_decay: 0.0
  betas: [0.9, 0.99]
  warmup_steps: 200
  lr_schedule: cosine
  grad_clip: 1.0
  log_every: 25
  val_every: 400
  save_every: 100  # a checkpoint every ~2 minutes on a CPU: an interrupted run loses little
  seed: 1234
  num_workers: 0
