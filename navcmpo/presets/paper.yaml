# GPU: the paper's backbone (NavDP-sized). DINOv2 weights load from local files
# given as model.rgb_weights / model.depth_weights; without them the ViTs start random.
sim:
  image_height: 224
  image_width: 224
  rgb_history: 8
  history_stride: 1
data:
  num_scenes: 10
  episodes_per_scene: 20
labels:
  num_aug: 8
model:
  encoder: dinov2
  freeze_rgb: true
  d_model: 384
  n_heads: 8
  fusion_layers: 2
  num_queries: 128
  decoder_layers: 16
  ffn_mult: 4
  dropout: 0.1
stage1:
  iters: 100000
  batch_size: 128
  lr: 1.0e-4
  warmup_iters: 1000
  lr_end_factor: 0.5
  ema_decay: 0.999
  ckpt_every: 5000
  num_workers: 8
stage2:
  iters: 500
  envs: 16
  steps_per_env: 128
  minibatch: 256
  scenes_per_family: 20
  epochs: 5
plan:
  candidates: 16
eval:
  episodes: 100
  scenes_per_family: 10
profile:
  device: cuda
reproduce:
  # `navcmpo reproduce --budget full` (for a GPU; never run): the paper preset's training, 4 DAgger rounds
  # (what made the CPU preset navigate), every sweep point, and the Stage 2 rows
  rounds: 4
  round_iters: 20000
  stage2: true
