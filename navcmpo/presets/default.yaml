# CPU quickstart: about 8 minutes on 2 cores (README). With 32 episodes and 1000 iterations navcmp
# reached 10% average SR (straight: 15%); with 256 episodes and 2000 iterations 17-22% (README).
sim:
  image_height: 64
  image_width: 64
  rgb_history: 4
data:
  num_scenes: 8
  episodes_per_scene: 8
  workers: 2
labels:
  num_aug: 4
  workers: 2
model:
  encoder: compact
  encoder_width: 32
  d_model: 64
  n_heads: 4
  num_queries: 16
  decoder_layers: 2
  ffn_mult: 4
stage1:
  # measured 3.3-4.7 it/s with 1 thread + 1 loader worker on 2 shared cores: ~8 min
  iters: 2000
  batch_size: 32
  threads: 1
  num_workers: 1
stage2:
  # 4 envs x 64 steps = 256 planning steps per iteration; envs in-process: on 2 shared cores one process
  # per env measured 0.34x the steps/s (benchmarks/bench_stage2.py, README)
  async_envs: false
  iters: 40
  envs: 4
  steps_per_env: 64
  minibatch: 64
  threads: 1
plan:
  candidates: 16
eval:
  episodes: 10
  scenes_per_family: 3
  workers: 2
