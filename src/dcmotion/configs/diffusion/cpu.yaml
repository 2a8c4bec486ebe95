# Residual diffusion on a 2-core CPU: the paper's process (T = 1000, linear betas 8.5e-4..0.012)
# with a smaller MLD-style denoiser and a short schedule. Sizes chosen here (the paper gives none).
model:
  target: residual
  condition: both
  d_model: 256
  num_layers: 5
  num_heads: 4
  ff_size: 512
  dropout: 0.0  # dropout masks cost a large share of a CPU step
  skip: true
  cond_drop_prob: 0.1
  noise:
    num_train_timesteps: 1000
    beta_start: 0.00085
    beta_end: 0.012
    beta_schedule: linear
    sampling_steps: 50
text:
  encoder: minilm
data:
  train_split: train
  val_split: val
  max_motion_length: 196
val_sampling_steps: 10
train:
  max_steps: 1500
  batch_size: 64
  lr: 2.0e-4
  weight_decay: 0.0
  betas: [0.9, 0.99]
  warmup_steps: 200
  lr_schedule: cosine
  grad_clip: 1.0
  log_every: 25
  val_every: 500
  save_every: 100  # a checkpoint every ~2 minutes on a CPU: an interrupted run loses little
  seed: 1234
