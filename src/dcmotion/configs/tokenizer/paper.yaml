# DC-VAE at the paper's sizes and schedule (section IV-A), for GPUs.
# N = 16 tokens of D = 256, K = 2048 codes, MLD's skip transformer (9 layers, 4 heads);
# AdamW lr 1e-4, no weight decay, batch 128, 6,000 epochs (HumanML3D: about 180 batches per
# epoch, so about 1.08M steps). Not given by the paper, chosen here: EMA codebook (decay 0.99,
# dead-code reset), commitment 0.02, residual dropout 0.1 and noise 0.1, joint loss 1.
model:
  kind: dc
  num_tokens: 16
  dim: 256
  num_codes: 2048
  num_layers: 9
  num_heads: 4
  ff_size: 1024
  dropout: 0.1
  skip: true
  token_mode: global
  max_len: 200
  ema: true
  decay: 0.99
  # MoMask's rule; counts are summed over GPUs: 8 x 128 x 16 tokens, about 8 per code and
  # step. On one GPU (about 1 per code and step) lower it to 0.1.
  dead_code_threshold: 1.0
  commitment_weight: 0.02
  residual_dropout: 0.1
  residual_noise: 0.1
  joints_weight: 1.0
data:
  train_split: train
  val_split: val
  max_motion_length: 196
train:
  max_steps: 1080000
  batch_size: 128
  lr: 1.0e-4
  weight_decay: 0.0
  betas: [0.9, 0.999]
  warmup_steps: 1000
  grad_clip: 1.0
  log_every: 100
  val_every: 5000
  save_every: 5000
  seed: 1234
  num_workers: 4
