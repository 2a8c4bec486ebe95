# Length estimator (MoMask's MLP) , MoMask settings (lr 1e-4, batch 64); the text size comes from the text encoder.
model:
  hidden: [512, 256, 128]
  dropout: 0.2
text:
  encoder: minilm
data:
  train_split: train
  val_split: val
train:
  max_steps: 100000
  batch_size: 64
  lr: 1.0e-4
  log_every: 50
  val_every: 500
  save_every: 500
  seed: 1234
