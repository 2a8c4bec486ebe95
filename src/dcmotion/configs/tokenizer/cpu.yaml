# DC-VAE small enough to train on a 2-core CPU in under 20 minutes (measured in
# docs/performance.md). Same method as `paper`, smaller sizes and a short schedule.
model:
  kind: dc
  num_tokens: 16
  dim: 128
  num_codes: 512
  num_layers: 5
  num_heads: 4
  ff_size: 256
  dropout: 0.0  # dropout is about 40% of a CPU step (its bernoulli masks); residual dropout and noise stay
  skip: true
  token_mode: global
  max_len: 200
  ema: true
  decay: 0.99
  # a batch has 32 x 16 = 512 tokens, about one per code and step: MoMask's threshold of 1
  # (for ~25 tokens per code and step) would reset half the codebook every step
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
  max_steps: 2400  # 0.47 s/step (benchmarks/bench_train.py); 17 min 37 s end to end, measured
  batch_size: 32
  lr: 2.0e-4
  weight_decay: 0.0
  betas: [0.9, 0.99]
  warmup_steps: 200
  lr_schedule: cosine
  grad_clip: 1.0
  log_every: 25
  val_every: 400
  save_every: 400
  seed: 1234
  num_workers: 0
