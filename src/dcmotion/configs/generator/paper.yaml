# Masked structural generator at MoMask's sizes (the paper gives none): 8 layers, 6 heads, d 384,
# ff 1024, dropout 0.2, condition dropout 0.1; AdamW lr 2e-4 with warm-up; batch 128 and about
# 3,000 epochs as the paper (HumanML3D ~180 batches per epoch: ~540k steps).
model:
  d_model: 384
  num_layers: 8
  num_heads: 6
  ff_size: 1024
  dropout: 0.2
  cond_drop_prob: 0.1
  schedule: cos2
text:
  encoder: minilm
train:
  max_steps: 540000
  batch_size: 128
  lr: 2.0e-4
  betas: [0.9, 0.99]
  weight_decay: 1.0e-5
  warmup_steps: 2000
  log_every: 100
  val_every: 5000
  save_every: 5000
  seed: 1234
  num_workers: 4
