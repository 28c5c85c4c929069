# CPU quickstart: minutes on 2 cores.
sim:
  image_height: 64
  image_width: 64
  rgb_history: 4
data:
  num_scenes: 2
  episodes_per_scene: 4
labels:
  num_aug: 4
model:
  encoder: compact
  encoder_width: 32
  d_model: 64
  n_heads: 4
  num_queries: 16
  decoder_layers: 2
  ffn_mult: 4
stage1:
  iters: 2000
  batch_size: 32
plan:
  candidates: 16
eval:
  episodes: 10
  scenes_per_family: 3
