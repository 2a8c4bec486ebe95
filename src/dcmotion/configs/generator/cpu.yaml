# Masked structural generator G_phi on a 2-core CPU. K, N and the text size come from the
# tokenizer and the text encoder. Sizes and schedule chosen here (the paper gives none).
model:
  d_model: 256
  num_layers: 4
  num_heads: 4
  ff_size: 512
  dropout: 0.0  # dropout masks cost a large share of a CPU step
  cond_drop_prob: 0.1
  schedule: cos2
text:
  encoder: minilm
data:
  train_split: train
  val_split: val
  max_motion_length: 196
train:
  max_steps: 2000  # with the 49 temporal tokens of the `cpu` tokenizer; measured in docs/generators.md
  batch_size: 64
  lr: 2.0e-4
  betas: [0.9, 0.99]
  weight_decay: 1.0e-5
  warmup_steps: 200
  lr_schedule: cosine
  grad_clip: 1.0
  log_every: 25
  val_every: 500
  save_every: 100  # a checkpoint every ~2 minutes on a CPU: an interrupted run loses little
  seed: 1234
