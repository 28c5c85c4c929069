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
  # measured 3.3 it/s with 1 thread + 1 loader worker on 2 shared cores: ~5 min
  iters: 1000
  batch_size: 32
  threads: 1
  num_workers: 1
plan:
  candidates: 16
eval:
  episodes: 10
  scenes_per_family: 3
