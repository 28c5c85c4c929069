# For tests: seconds on 2 cores. Values not listed take the pydantic defaults.
sim:
  image_height: 32
  image_width: 32
  rgb_history: 2
  max_episode_s: 30.0
data:
  families: [cluttered-easy]
  num_scenes: 1
  episodes_per_scene: 2
  max_frames_per_episode: 60
labels:
  num_aug: 2
model:
  encoder: compact
  encoder_width: 8
  d_model: 32
  n_heads: 2
  num_queries: 4
  decoder_layers: 1
  ffn_mult: 2
stage1:
  iters: 20
  batch_size: 8
  warmup_iters: 2
  ckpt_every: 10
  log_every: 5
stage2:
  iters: 2
  families: [cluttered-easy]
  scenes_per_family: 1
  envs: 2
  async_envs: false
  steps_per_env: 6
  epochs: 2
  minibatch: 6
  value_warmup_iters: 0
  value_hidden: 16
  candidates: 2
  ckpt_every: 1
  threads: 1
plan:
  candidates: 4
eval:
  families: [cluttered-easy]
  episodes: 2
  scenes_per_family: 1
profile:
  repeats: 3
  warmup: 1
aggregate:
  episodes: 1
  max_frames_per_episode: 5
  rounds: 1
  round_iters: 2
reproduce:
  sweep_steps: [1, 2]
  sweep_eta: [0.0, 0.4]
