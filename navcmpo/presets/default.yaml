# CPU quickstart: about 41 minutes on 2 idle cores, 26 of them the Stage 1 chain and its evals (docs/results.md).
# Expert data alone (256 episodes, 2000 iterations) reached 17-22% average SR (straight: 15%); the DAgger
# rounds' learning curve is in the README.
sim:
  # the expert keeps 0.2 m beyond the radius where it can (0.1 before): same chain at 2 steps, 100 episodes:
  # 58% SR, stuck 42, against 50% and 50 at 0.1, and 45% and 55 at 0.3 (README); the expert stays at 100%
  expert_margin: 0.2
  image_height: 64
  image_width: 64
  rgb_history: 4
  # the policy reads its last 8 poses (4 s of odometry): the same chain reached 78% SR (stuck 19) against
  # 62% (stuck 38) without them; the stuck robots were mostly pinned by a wall beside them, out of view (README)
  odometry: 8
  # a local grid of what the last 9 planning steps' depth showed around the body, placed with that odometry:
  # on two data-and-training seeds dingo 79/80% against 76/72% without it, go2 (no Stage 2) 79/68% against
  # 34/35%; side-pinned stuck 10/12 against 15/13 (docs/results.md, "What the robot saw")
  memory: 8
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
generator:
  # navcmp samples in 2 MeanFlow steps here (the paper's 5 stay in the paper preset): on the second
  # episode set (seed 1, the previous checkpoint) 48% SR at 2 steps, 49% at 3, 50% at 5 (differences
  # within +-15 points), and 2 steps put planning at about half of navdp's 10 (README, "Planning latency")
  method_steps:
    navcmp: 2
stage1:
  # the store in RAM, 2 threads, no loader worker: 8.8 it/s against 5.7 with 1 thread + 1 worker reading
  # the store per batch (same batches; 300 iterations on the quickstart's last store, idle machine)
  iters: 1800
  batch_size: 32
  threads: 2
  num_workers: 0
  memory_gb: 4
  # the checkpoints hold an exponential moving average of the weights: the same chain reached 62% SR
  # (stuck 38) against 59% (stuck 41) without it, steps ~15% dearer; another training seed: 53% (README)
  ema_decay: 0.995
  near_repeat: 4
stage2:
  # 16 envs, one per training scene (4 families x 4), stepped in-process and planned in one batch (16 x 16
  # candidates, CGTR, the critic's ranking), 32 steps each: 512 planning steps per iteration. Frozen Stage 1
  # encoders: each stored step is encoded once.
  async_envs: false
  train_encoder: false
  iters: 20
  envs: 16
  steps_per_env: 32
  minibatch: 128
  threads: 2
  # V alone for 2 iterations, then until it explains 30% of the returns (at most 6 more)
  value_warmup_iters: 2
  value_warmup_ev: 0.3
  value_warmup_max: 6
  # the actor's step and BC's weight: with 1e-4 and 0.1 go2 gained +26 to +28 points on three seeds from a
  # checkpoint without the grid (3e-5 and 1.0: +0 to +18); +0 to +6 from the grid's (docs/results.md, "Stage 2")
  lr_actor: 1.0e-4
  w_bc: 0.1
  # the learning curve: 48 validation episodes in the training scenes at 0 (Stage 1's weights) and every 5
  # iterations (checkpoints 5 iterations apart validate far apart); OUT/best is the best, which the quickstart
  # evaluates
  val_every: 5
  val_episodes: 48
  ckpt_every: 5
  critic_candidates: null
plan:
  candidates: 16
  # pass over candidates that push the body onto what the local grid holds: on the two grid checkpoints,
  # paired on the benchmark's episodes, dingo 85/87% against 79/80%, go2 (Stage 1) 85/78% against 79/68%,
  # side-pinned stuck 0/4 against 10/12 (docs/results.md, "A way out when blocked")
  guard: true
  # without a goal, where a contact ends the episode, the guard keeps a radius 0.3 m larger off the grid: chosen
  # on a seed no other choice uses, then 102.6 s survived on the benchmark against 97.8 s (docs/results.md,
  # "No goal"); plans to a goal keep guard_margin 0
  nogoal_guard_margin: 0.3
aggregate:
  # quickstart: 4 rounds of 96 episodes, the expert driving half the steps in the first, none after
  episodes: 96
  beta: 0.5
  beta_decay: 0.0
  candidates: 4
  rounds: 4
  round_iters: 900
  # with scene files and --mix-families, half of each round in the files and half round the procedural
  # scenes: the fine-tune keeps seeing on-policy states in the families (CHANGELOG.md, "Choosing the rounds")
  file_share: 0.5
  workers: 2
quickstart:
  # the go2 pair (before / after Stage 2) on the benchmark's 100 episodes (eval.episodes per family), paired as the
  # README's go2 table: 10 per family saved about 5 minutes but left intervals too wide to tell the two apart
  adapt_episodes: null
scene_files:
  # a building from a file gets 96 expert episodes (a procedural scene 8): the quickstart on scene files
  # starts from them, and its rounds aggregate aggregate.episodes more there (CHANGELOG.md)
  episodes: 96
eval:
  episodes: 25
  scenes_per_family: 3
  workers: 2
profile:
  # one robot's planner on one core, as the README's latency figures (without it the profile took the
  # threads stage1 left set in the quickstart's process)
  threads: 1
reproduce:
  # `navcmpo reproduce --budget quick`: every method (and navcmp without OPP) trains the quickstart's chain
  # smaller, 1200 iterations + 3 DAgger rounds of 96 episodes x 600 (the quickstart's 1800 + 4 x 900 with
  # their rollouts take about 20 minutes a method), so that 5 chains (50-55 min; 63.5 with the grid), 11 learned-policy evaluations
  # of 100 episodes (1-3 min each), expert, straight and the profile took 70-75 minutes from a fresh clone on 2
  # idle cores without the grid, 83.5 with it (docs/tutorials/reproduce.md, per step); steps 3, eta 0.2 and 0.8 are left
  # out (the full budget has them)
  iters: 1200
  rounds: 3
  round_iters: 600
  sweep_steps: [1, 2, 5]
  sweep_eta: [0.0, 0.4]
