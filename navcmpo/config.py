"""Typed configuration for every stage, and the presets `tiny`, `default`, `paper`.

A config is resolved in layers: the pydantic defaults, then the preset file
(`navcmpo/presets/<name>.yaml`), then an optional user YAML file, then dotted
overrides (`stage1.lr=3e-4`) and options of the command line. Unknown keys are
errors, so a typo never silently falls back to a default. The resolved config
is stored in every artifact (`NavcmpoConfig.model_dump(mode="json")`).
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, StrictInt, ValidationError, field_validator, model_validator

from navcmpo.errors import ConfigError
from navcmpo.methods import METHODS, Method

PRESET_DIR = Path(__file__).parent / "presets"
PRESETS = ("tiny", "default", "paper")
FAMILIES = ("cluttered-easy", "cluttered-hard", "home", "commercial")
CUSTOM = "custom"  # the family of scenes from files (navcmpo.sim.mesh_scenes)
MEMORY_KEYS = ("memory", "memory_cells", "memory_cell", "memory_heights", "memory_range")  # sim's local grid
# sim keys that shape a policy's observation: a checkpoint's network was trained on them, so eval, Stage 2 and
# --init / --resume take or require the checkpoint's
OBSERVATION_KEYS = ("image_height", "image_width", "rgb_history", "history_stride", "odometry", "depth_min", "depth_max",
                    *MEMORY_KEYS)
ROBOTS = ("dingo", "go2")


def observation_mismatch(sim, other) -> str:
    """'' where two SimConfigs shape observations alike, else 'key A vs B, ...' for the OBSERVATION_KEYS that differ."""
    return ", ".join(f"sim.{k} {getattr(sim, k)} vs {getattr(other, k)}" for k in OBSERVATION_KEYS
                     if getattr(sim, k) != getattr(other, k))


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class SimConfig(Section):
    """Simulator, camera images and episode rules (DESIGN sections 3-4)."""

    image_height: int = Field(64, ge=8)
    image_width: int = Field(64, ge=8)
    rgb_history: int = Field(4, ge=1, description="RGB frames in an observation, the last is current")
    history_stride: int = Field(1, ge=1, description="planning steps between history frames")
    odometry: int = Field(0, ge=0, description="past planning-step poses in the observation (`odom`, robot frame) "
                          "and the policy's input; 0 = none (the RGB history alone)")
    memory: int = Field(0, ge=0, description="past planning steps whose depth frames, with the current one, are "
                        "fused into the egocentric local grid (`grid`, navcmpo.sim.memory) the policy reads; "
                        "0 = no grid")
    memory_cells: int = Field(32, ge=4, description="cells along each side of the local grid")
    memory_cell: float = Field(0.1, gt=0, description="side of a local-grid cell, metres")
    memory_heights: tuple[float, float] = Field((0.15, 1.0), description="heights above the floor (metres) "
                                                "of the depth points that mark a cell occupied; lower ones "
                                                "mark it seen floor")
    memory_range: float = Field(2.0, gt=0, description="depth readings beyond this (metres) stay out of the "
                                "local grid: a swaying camera's (go2) far floor points would rise into the band")
    control_hz: float = Field(10.0, gt=0, description="controller and kinematics rate")
    plan_interval_s: float = Field(0.5, gt=0, description="time one planned trajectory is followed")
    max_episode_s: float = Field(120.0, gt=0)
    success_radius: float = Field(1.0, gt=0)
    stuck_window_s: float = Field(15.0, gt=0, description="window for stuck detection")
    stuck_distance: float = Field(0.1, ge=0, description="stuck if moved less than this in the window")
    grid_resolution: float = Field(0.05, gt=0)
    expert_margin: float = Field(0.1, ge=0, description="clearance beyond the radius the expert keeps where it can, metres")
    depth_min: float = 0.1
    depth_max: float = 5.0

    @model_validator(mode="after")
    def _check_memory(self) -> "SimConfig":
        low, high = self.memory_heights
        if not 0 <= low < high:
            raise ValueError(f"sim.memory_heights {list(self.memory_heights)}: give [low, high] metres with "
                             "0 <= low < high, e.g. [0.15, 1.0]")
        return self


class DataBuildConfig(Section):
    """`navcmpo data build`: which scenes, how many episodes, which robot."""

    families: list[str] = Field(default_factory=lambda: list(FAMILIES))
    num_scenes: int = Field(2, ge=1, description="scenes per family")
    episodes_per_scene: int = Field(4, ge=1)
    robot: str = "dingo"
    recovery_fraction: float = Field(0.3, ge=0, le=1, description="episodes started off the expert path")
    max_frames_per_episode: int = Field(400, ge=2)
    workers: int = Field(1, ge=1)

    @model_validator(mode="after")
    def _check(self) -> "DataBuildConfig":
        _check_names("scene family", self.families, FAMILIES)
        _check_names("robot", [self.robot], ROBOTS)
        return self


class LabelConfig(Section):
    """`navcmpo data label`: OPP, trajectories, augmentation, critic scores."""

    num_aug: int = Field(4, ge=0, description="augmented trajectories per frame")
    trajectory: Literal["plan", "trace"] = Field(
        "plan", description="expert label: the planner's answer at the frame (frames/expert) or the driven trace")
    waypoints: int = Field(24, ge=2, description="waypoints of a trajectory everywhere: NavEnv's action, the expert, "
                           "the labels, the network")
    spacing: float = Field(0.1, gt=0, description="arc length between waypoints, metres")
    opp_sectors: int = 12
    opp_max: float = 5.0
    safety_margin: float = Field(0.1, ge=0, description="d_safe = robot radius + margin")
    lambda_c: float = 5.0
    lambda_g: float = 0.1
    rotate_max: float = math.pi / 3
    lateral_max: float = Field(0.6, ge=0, description="largest lateral offset of an augmented path")
    aug_kinds: list[str] = Field(
        default_factory=lambda: ["rotate", "lateral", "obstacle", "arc"],
        description="augmentations, cycled over the num_aug slots (navcmpo.data.augment.AUG_KINDS)",
    )
    robot_radius: float | None = Field(None, gt=0, description="None = the radius of the store's robot")
    later_goal_prob: float = Field(0.5, ge=0, le=1, description="loader: chance of a goal at a later frame")
    chunk_frames: int = Field(256, ge=1, description="frames labelled per task (and per zarr chunk)")
    workers: int = Field(1, ge=1)

    @model_validator(mode="after")
    def _check(self) -> "LabelConfig":
        _check_names("augmentation", self.aug_kinds, ("rotate", "lateral", "obstacle", "arc"))
        if self.num_aug and not self.aug_kinds:
            raise ValueError("aug_kinds is empty but num_aug > 0; list at least one augmentation")
        return self


class ModelConfig(Section):
    """Backbone shared by all methods (encoders, fusion, decoder, heads)."""

    encoder: Literal["compact", "dinov2"] = "compact"
    rgb_weights: str | None = Field(None, description="local DINOv2 HF dir or .pth for the RGB encoder")
    depth_weights: str | None = Field(None, description="local DINOv2/Depth-Anything .pth for depth")
    freeze_rgb: bool = True
    encoder_width: int = Field(32, ge=4, description="channels of the compact CNN encoder")
    compact_variant: Literal["cnn", "cnn_pool", "patch"] = Field("patch", description="compact encoder stem (chosen by benchmarks/bench_train.py --encoders)")
    critic_goal: bool = Field(True, description="the critic reads the goal token with h (its score has a goal term)")
    critic_fork: bool = Field(False, description="the critic has a decoder of its own (Stage 2 forks it from the shared "
                              "one, so that the actor's and the critic's updates do not move each other)")
    d_model: int = Field(64, ge=8)
    n_heads: int = Field(4, ge=1)
    fusion_layers: int = Field(1, ge=1)
    num_queries: int = Field(16, ge=1)
    decoder_layers: int = Field(2, ge=1)
    ffn_mult: int = Field(4, ge=1)
    dropout: float = Field(0.0, ge=0, lt=1)
    trajectory: Literal["scaled_xy", "pooled_deltas"] = Field(
        "scaled_xy", description="what the generator models (navcmpo.models.trajectory); pooled_deltas = before v0.2")
    goal_kinds: list[Literal["point", "none", "image", "pixel"]] = Field(
        default_factory=lambda: ["point"], description="the goals the policy is trained for: point goals; with none "
        "also no goal (exploration: a learned token in the goal's place for stage1.nogoal_share of the items); with "
        "image also image goals (a later frame of the same episode, encoded with the current frame, for "
        "stage1.image_share of the items); with pixel also pixel goals (where the goal lies in the current frame, a "
        "mask read with the depth, for stage1.pixel_share of the items)")

    @field_validator("goal_kinds")
    @classmethod
    def _check_goals(cls, kinds: list[str]) -> list[str]:
        if "point" not in kinds or len(set(kinds)) != len(kinds):
            raise ValueError(f"model.goal_kinds {kinds}: give point, and none for no-goal exploration, image for "
                             "image goals or pixel for pixel goals, each once, e.g. [point, none, image, pixel]")
        # one order, so that the same kinds are the same recipe (and network) however they were listed
        return [k for k in ("point", "none", "image", "pixel") if k in kinds]


class GeneratorConfig(Section):
    """The trajectory generator; `method` selects a row of the paper's table."""

    method: str = "navcmp"
    steps: int | None = Field(None, ge=1, description="sampling steps of whatever method runs; None = method_steps' or the method's default")
    method_steps: dict[str, Annotated[StrictInt, Field(ge=1)]] = Field(default_factory=dict, description="a preset's sampling steps per method where "
                                         "they differ from the method table (navcmpo.methods); steps overrides them")
    flow_ratio: float | None = Field(None, ge=0, le=1, description="MeanFlow: fraction of the batch with r = t; None = the method's (navcmpo.methods)")
    t_mu: float = -0.4
    t_sigma: float = 1.0
    adaptive_p: float = 1.0
    adaptive_c: float = 1e-2
    ddpm_train_steps: int = 10
    dispersive_weight: float = 0.5
    dispersive_tau: float = 1.0
    ddpm_clip: float = Field(3.0, gt=0, description="DDPM clip_sample range in normalised-delta units")

    @model_validator(mode="after")
    def _check(self) -> "GeneratorConfig":
        _check_names("method", [self.method, *self.method_steps], tuple(METHODS))
        return self

    @property
    def spec(self) -> Method:
        """The method's row of the method table (navcmpo.methods)."""
        return METHODS[self.method]

    @property
    def sample_steps(self) -> int:
        if self.steps is not None:
            return self.steps
        return self.method_steps.get(self.method, self.spec.steps)

    @property
    def mean_flow_ratio(self) -> float | None:
        return self.flow_ratio if self.flow_ratio is not None else self.spec.flow_ratio


class Stage1Config(Section):
    """`navcmpo train stage1`: supervised pre-training (paper eq. Stage1)."""

    iters: int = Field(2000, ge=1)
    batch_size: int = Field(32, ge=1)
    lr: float = Field(3e-4, gt=0)
    weight_decay: float = Field(1e-4, ge=0)
    warmup_iters: int = Field(100, ge=0)
    lr_end_factor: float = Field(0.1, gt=0, le=1)
    grad_clip: float = Field(1.0, gt=0)
    ema_decay: float = Field(0.0, ge=0, lt=1, description="0 disables EMA")
    nogoal_share: float = Field(0.25, ge=0, lt=1, description="chance of an item trained without a goal where "
                                "model.goal_kinds has none (its critic labels score safety, and progress with "
                                "nogoal_explore)")
    nogoal_explore: float = Field(0.0, ge=0, description="no-goal items: their critic labels add this weight x the "
                                  "distance (m) from a trajectory's last waypoint to the nearest position the robot "
                                  "held over its odometry window (sim.odometry) and now, so that moving on into space "
                                  "it has not just passed scores above turning back; 0 = safety alone")
    image_share: float = Field(0.25, ge=0, lt=1, description="chance of an item trained with an image goal where "
                               "model.goal_kinds has image, among the items that have a later frame of the same "
                               "expert-driven episode at least one trajectory horizon along its path and were not "
                               "drawn without a goal: that frame's RGB, its point goal hidden")
    image_near: float | None = Field(None, gt=0, description="metres along the expert's path from which an image "
                                     "goal's later frame is drawn; None = one trajectory horizon, as later point "
                                     "goals (the last metres before a goal then never take an image goal)")
    pixel_share: float = Field(0.25, ge=0, lt=1, description="chance of an item trained with a pixel goal where "
                               "model.goal_kinds has pixel, among the items drawn with neither no goal nor an "
                               "image goal: its goal (the episode's or a later frame's) on the floor projected into "
                               "the current frame (off-screen: the edge it lies beyond), its point goal hidden")
    ckpt_every: int = Field(500, ge=1)
    log_every: int = Field(10, ge=1)
    num_workers: int = Field(0, ge=0)
    threads: int | None = Field(None, ge=1, description="torch intra-op threads; None = torch's default (on a busy machine 1 is often faster)")
    memory_gb: float = Field(0.0, ge=0, description="read the store's images and labels into RAM once when they fit "
                             "in this many GiB (0 = read them from the store per batch); one copy per process "
                             "(per rank under torchrun, per loader worker where workers are spawned)")
    w_gen: float = 1.0
    w_opp: float = 0.5
    w_critic: float = 0.2
    w_aux: float = 0.5
    opp: bool | None = Field(None, description="OPP loss; None = the method's default (navcmpo.methods: on for navcmp only)")
    near_distance: float = Field(0.7, ge=0, description="frames whose nearest obstacle is closer (m) count as near")
    near_repeat: int = Field(1, ge=1, description="times a near frame appears per epoch (1 = uniform sampling)")
    critic_samples: int = Field(0, ge=0, description="generator samples per item the critic also learns to score (0 = off)")
    critic_sample_steps: int = Field(1, ge=1, description="sampling steps of those samples")


class Stage2Config(Section):
    """`navcmpo train stage2`: PPO over the MeanFlow chain in NavEnv (DPPO / DMPO practice, REFERENCES.md)."""

    iters: int = Field(40, ge=1, description="PPO iterations (rollout + update)")
    robot: str = Field("go2", description="the embodiment to adapt to")
    families: list[str] = Field(default_factory=lambda: list(FAMILIES))
    scenes_per_family: int = Field(4, ge=1, description="training scenes per family (seeds the benchmark never uses)")
    envs: int = Field(4, ge=1, description="environments stepped in parallel")
    async_envs: bool = Field(True, description="one process per environment (gymnasium AsyncVectorEnv); off = in-process")
    steps_per_env: int = Field(64, ge=1, description="planning steps per environment per iteration")
    ft_steps: int | None = Field(None, ge=0, description="K_ft: the last chain steps that are Gaussian and scored "
                                 "(all steps run the fine-tuned network, as eval does); None = all")
    sigma: float = Field(0.2, gt=0, description="std of the stochastic steps in z units (scaled_xy: 0.1 = 1 cm on a 0.1 m "
                         "waypoint step); benchmarks/bench_stage2.py prints the spread it gives at the pursuit point")
    sigma_min: float = Field(0.01, ge=0, description="floor of sigma")
    noise_clip: float = Field(3.0, gt=0)
    logprob_min: float = -5.0
    logprob_max: float = 2.0
    logprob_waypoints: int | None = Field(None, ge=1, description="waypoints whose dimensions the step log-probability "
                                          "sums: None = the prefix the tracker can reach in one planning interval "
                                          "(robot v_max x plan interval + the pursuit lookahead); the rest is never "
                                          "executed and carries no reward")
    candidates: int | None = Field(None, ge=1, description="candidates a rollout step ranks, as eval plans; None = the "
                                   "checkpoint's plan.candidates")
    gamma: float = Field(0.99, gt=0, le=1)
    gae_lambda: float = Field(0.95, ge=0, le=1)
    gamma_denoise: float = Field(0.9, gt=0, le=1, description="advantage discount over the chain: gamma_den^(T-1-k)")
    clip: float = Field(0.1, gt=0, le=0.5, description="PPO ratio clip (measured on the default preset: 0.05 clipped "
                        "30-52% of the ratios, 0.1 clipped 10-28%)")
    epochs: int = Field(5, ge=1)
    minibatch: int = Field(64, ge=1, description="environment steps per minibatch")
    target_kl: float | None = Field(0.01, gt=0, description="stop the epochs when approx_kl exceeds it; None = never")
    lr_actor: float = Field(3e-5, ge=0, description="0 = the exact control: the generator stays Stage 1's")
    lr_value: float = Field(1e-3, gt=0)
    value_warmup_iters: int = Field(2, ge=0, description="first iterations update the value network only")
    value_warmup_ev: float | None = Field(None, le=1, description="after value_warmup_iters, keep training V only until "
                                          "its explained variance on the iteration's returns reaches this (at most "
                                          "value_warmup_max iterations); None = no such gate")
    value_warmup_max: int = Field(10, ge=0, description="the most value-only iterations the explained-variance gate adds")
    value_coef: float = Field(0.5, ge=0)
    value_hidden: int = Field(256, ge=8)
    grad_clip: float = Field(1.0, gt=0)
    reward_scale: bool = Field(True, description="divide rewards by a running std of the discounted return")
    bc: bool = Field(True, description="BC regularisation to the frozen Stage 1 policy")
    w_bc: float = Field(1.0, ge=0, description="weight of BC: the KL (nats) of each fine-tuned chain step's Gaussian "
                        "from the frozen Stage 1 step's at the stored chain states, the ratio's units (metrics: bc_loss, "
                        "and bc_share, its part of the actor gradient)")
    critic_update: bool = Field(True, description="adapt the trajectory critic to the robot: it learns the true scores "
                                "(the label function with this robot's radius and d_safe, from the scene's points) of "
                                "the candidates it ranked at visited states")
    w_critic: float | None = Field(None, ge=0, description="None = stage1.w_critic")
    critic_candidates: int | None = Field(None, ge=1, description="of each replayed state's ranked candidates, the "
                                          "critic loss of a minibatch reads this many, drawn afresh (the critic's "
                                          "forward and backward grow with it); None = all")
    critic_replay: int = Field(5, ge=1, description="iterations of ranked candidates the critic update draws from")
    critic_epochs: int = Field(3, ge=1, description="the critic update's states per iteration, in units of the "
                               "iteration's own (envs x steps_per_env), drawn without replacement from the replay")
    critic_minibatch: int = Field(64, ge=1, description="states per step of the critic update")
    critic_fork: bool = Field(True, description="the critic gets a decoder of its own, a copy of Stage 1's shared one: "
                              "PPO and BC then move the generator only and the critic loss the critic only "
                              "(shared, each update also moves the other); off = NavDP's shared decoder")
    lr_critic: float = Field(3e-4, gt=0, description="learning rate of the forked critic decoder")
    # the reward NavEnv pays (navcmpo.sim.env): return and success agree (a success pays more than any failure
    # from the same state; a stuck end costs; safety is shaped by clearance, not a flat fine per step)
    reward_progress: float = Field(1.0, ge=0, description="reward per metre of geodesic progress")
    reward_clearance: float = Field(0.2, ge=0, description="penalty per step at contact, falling linearly to 0 at d_safe")
    reward_collision: float = Field(0.5, ge=0, description="penalty per step in which a control step was blocked")
    reward_success: float = Field(10.0, ge=0, description="bonus when the episode ends at the goal")
    reward_stuck: float = Field(5.0, ge=0, description="penalty when the episode ends stuck")
    train_encoder: bool = Field(True, description="fine-tune the observation encoders and goal embeddings (policy and "
                                "value); off: the Stage 1 features stay frozen, are computed once per stored step, "
                                "and only the decoder, critic and value head train (the CPU preset)")
    ckpt_every: int = Field(5, ge=1)
    threads: int | None = Field(None, ge=1, description="torch intra-op threads")
    val_every: int | None = Field(None, ge=1, description="iterations between validations (a multiple of ckpt_every): "
                                  "closed-loop SR of the checkpoint on val_episodes episodes in the training scenes, "
                                  "planned as eval plans; also before the first iteration and at the end; the best "
                                  "checkpoint is kept in OUT/best; None = off")
    val_episodes: int = Field(24, ge=1, description="validation episodes (fixed for the run, never the benchmark's)")
    val_seed: int = Field(0, ge=0, description="seed of the validation episodes")
    val_workers: int = Field(2, ge=1, description="processes that run the validation episodes")

    @model_validator(mode="after")
    def _check(self) -> "Stage2Config":
        _check_names("family", self.families, FAMILIES)
        _check_names("robot", [self.robot], ROBOTS)
        if self.val_every is not None and self.val_every % self.ckpt_every:
            raise ValueError(f"val_every {self.val_every} must be a multiple of ckpt_every {self.ckpt_every} "
                             "(a validation runs a saved checkpoint)")
        return self


class PlanConfig(Section):
    """Inference: candidates, steps, CGTR (DESIGN section 3)."""

    candidates: int = Field(16, ge=1)
    cgtr: bool | None = Field(None, description="critic-guided refinement; None = the method's default (navcmpo.methods: on for navcmp only)")
    eta: float = Field(0.4, ge=0, allow_inf_nan=False, description="CGTR step; with model.trajectory=scaled_xy eta*delta bounds the move in metres")
    delta: float = Field(1.0, gt=0, allow_inf_nan=False)
    fallback: float | None = Field(None, allow_inf_nan=False, description="NavDP's rule: turn in place when the best critic score is below this (None = off)")
    hold_turn: bool = Field(True, description="hysteresis: while the last executed plan turns the robot in place one "
                            "way, candidates that turn it in place the other way are not chosen (unless all do)")
    guard: bool = Field(False, description="with the local grid (sim.memory): candidates whose first metre pushes the "
                        "body onto what the grid holds are not chosen, unless all do (navcmpo.sim.memory.drives_into)")
    guard_margin: float = Field(0.0, ge=0, allow_inf_nan=False, description="metres added to the body "
                                "radius the guard uses: a plan is passed over where a waypoint comes within radius + "
                                "margin (less half a cell) of an occupied cell's centre (0 = the radius alone)")
    nogoal_guard_margin: float = Field(0.0, ge=0, allow_inf_nan=False, description="the guard's margin for plans "
                                       "without a goal (no-goal exploration, where a contact ends the episode); "
                                       "plan.guard_margin is that of plans to a point, image or pixel goal")


class AggregateConfig(Section):
    """`navcmpo data aggregate`: DAgger (navcmpo.train.aggregate); `rounds` and after are the quickstart's."""

    episodes: int = Field(64, ge=1, description="new episodes, spread over the store's scenes")
    families: list[str] | None = Field(None, description="drive only in the store's scenes of these families "
                                       "(custom: the scene files); None = in all of them")
    file_share: float | None = Field(None, ge=0, le=1, description="share of the new episodes driven in the "
                                     "store's file scenes when it drives in file and procedural scenes both; "
                                     "None = spread evenly over the scenes (the scene-file quickstart: None = "
                                     "drive in the files only)")
    beta: float = Field(0.5, description="chance that a step executes the expert's plan instead of the policy's")
    candidates: int | None = Field(None, ge=1, description="policy candidates per plan; None = the checkpoint's")
    cgtr: bool | None = Field(None, description="CGTR while rolling out; None = the checkpoint's")
    max_frames_per_episode: int = Field(240, ge=2)
    workers: int = Field(1, ge=1)
    threads: int = Field(1, ge=1, description="torch threads per process, whatever the worker count (thread counts "
                         "change the float rounding of plans, so any --workers gives the same arrays)")
    rounds: int = Field(0, ge=0, description="quickstart: aggregate-label-train rounds after the first training")
    beta_decay: float = Field(0.5, ge=0, le=1, description="quickstart: round r uses beta * beta_decay^(r-1) (0: beta, then the pure policy)")
    round_iters: int | None = Field(None, ge=1, description="quickstart: iterations of each round's fine-tune (None = stage1.iters)")
    round_critic_samples: int | None = Field(None, ge=0, description="quickstart: stage1.critic_samples of each round's "
                                             "fine-tune (None = stage1's)")

    @model_validator(mode="after")
    def _check(self) -> "AggregateConfig":
        _check_names("scene family", self.families or [], (*FAMILIES, CUSTOM))
        return self


class QuickstartConfig(Section):
    """`navcmpo quickstart`: the embodiment adaptation after the Stage 1 rounds (issue 10); the chain on scene
    files (issue 26)."""

    stage2: bool = Field(True, description="fine-tune the last navcmp checkpoint on stage2.robot (Stage 2) and "
                         "evaluate it there before and after (summaries navcmp-ROBOT and navcmpo-ROBOT)")
    adapt_episodes: int | None = Field(None, ge=1, description="episodes per family of those two evaluations; "
                                       "None = eval.episodes")
    route_episodes: int = Field(40, ge=1, description="with scene files: held-out routes evaluated per training "
                                "file (start-goal pairs from seeds training never used), and episodes per held-out file")
    held_out_files: int | None = Field(None, ge=0, description="with scene files: the last N listed are held out of "
                                       "training and evaluated as unseen buildings; None = a quarter (at least 1) "
                                       "of two or more files, none of one")
    init_share: float = Field(0.25, ge=0, lt=1, description="with --init: the delivered checkpoint "
                              "(ckpt_METHOD_blend, evaluated as METHOD) blends the last round's weights with the "
                              "init's, this share the init's (WiSE-FT), so the fine-tune keeps what the init knew "
                              "elsewhere; 0 = the last round's checkpoint as it is")
    replay_init: bool = Field(True, description="with scene files, --init and --mix-families: the expert store "
                              "starts as a copy of the store the init was trained on (its lineage's), so the "
                              "fine-tune keeps seeing the init's own data; false: fresh procedural expert episodes")


class ReproduceConfig(Section):
    """`navcmpo reproduce` (navcmpo.reproduce, issue 23): the paper's tables under one budget. Every variant
    trains the quickstart's chain (expert data -> Stage 1 -> DAgger rounds, each aggregating with its own
    policy) at the sizes below (None = the preset's stage1 / aggregate values), then every cell is evaluated
    on eval's episodes."""

    methods: list[str] = Field(default_factory=lambda: ["navdp", "flownav", "mp1", "navcmp"],
                               description="the main table's methods (--methods)")
    iters: int | None = Field(None, ge=1, description="Stage 1 iterations from scratch (None = stage1.iters)")
    rounds: int | None = Field(None, ge=0, description="DAgger rounds (None = aggregate.rounds)")
    round_iters: int | None = Field(None, ge=1, description="iterations of each round (None = aggregate.round_iters)")
    ablations: bool = Field(True, description="navcmp without OPP (trained), without CGTR and with K = 1 (at eval)")
    sweep_steps: list[Annotated[StrictInt, Field(ge=1)]] = Field(
        default_factory=lambda: [1, 2, 3, 5], description="navcmp's MeanFlow steps, each with and without CGTR")
    sweep_eta: list[Annotated[float, Field(ge=0, allow_inf_nan=False)]] = Field(
        default_factory=lambda: [0.0, 0.2, 0.4, 0.8], description="navcmp's CGTR step sizes (0 = CGTR off exactly)")
    stage2: bool = Field(False, description="the Stage 2 rows on stage2.robot: navcmpo, without BC, without critic "
                         "adaptation (train stage2 with the preset's settings)")
    workers: int = Field(1, ge=1, description="variant chains trained at once, one process each (evaluations stay "
                         "one at a time with eval.workers); 1 on 2 cores: two trainings would share them")

    @model_validator(mode="after")
    def _check(self) -> "ReproduceConfig":
        _check_names("method", self.methods, tuple(METHODS))
        if not self.methods:
            raise ValueError("methods is empty; list at least one of " + ", ".join(METHODS))
        return self


class EvalConfig(Section):
    """`navcmpo eval`: the point-goal benchmark, its episodes with image or pixel goals, or no-goal exploration from their starts."""

    task: Literal["pointgoal", "imagegoal", "pixelgoal", "nogoal"] = Field(
        "pointgoal", description="pointgoal: reach the episode's goal (SR, SPL); imagegoal: reach it given only the "
        "image a camera at the goal sees, facing the way the expert arrives (SR, SPL); pixelgoal: reach it given only "
        "where it lies in each frame (navcmpo.sim.memory.pixel_goal; SR, SPL); nogoal: explore from the "
        "episode's start without a goal until contact, stuck or sim.max_episode_s (time survived, area explored)")
    explore_cell: float = Field(0.1, gt=0, description="nogoal: the world cells (metres) the area explored counts "
                                "when a depth reading falls in them")
    families: list[str] = Field(default_factory=lambda: list(FAMILIES))
    episodes: int = Field(10, ge=1, description="episodes per family")
    scenes_per_family: int = Field(3, ge=1)
    robot: str = "dingo"
    workers: int = Field(1, ge=1)
    seed: int = Field(0, ge=0, description="seed of the episode sets and of the policy's sampling noise")
    odometry: Literal["true", "estimated", "none"] = Field(
        "true", description="what a checkpoint with sim.odometry or sim.memory reads (and places its grid with): "
        "the simulator's poses (true), poses "
        "estimated from its own executed plans as `navcmpo serve` estimates them for clients that send no "
        "pose_data (estimated), or none (the robot seen as standing still)")
    runtime: Literal["torch", "onnx", "onnx-int8"] = Field("torch", description="what plans for a checkpoint: "
                                                           "PyTorch, or ONNX Runtime on the graphs of `navcmpo export` "
                                                           "(eval.export), onnx-int8 with its int8 encoders")
    export: str | None = Field(None, description="with runtime onnx: the export directory of the checkpoint")

    @model_validator(mode="after")
    def _check(self) -> "EvalConfig":
        _check_names("scene family", self.families, FAMILIES)
        _check_names("robot", [self.robot], ROBOTS)
        if self.runtime != "torch" and not self.export:
            raise ValueError("runtime onnx needs the export directory: --export DIR (from `navcmpo export`)")
        return self


class SceneFileConfig(Section):
    """Scenes from mesh, URDF or SDF files (family `custom`, navcmpo.sim.mesh_scenes): `--scene-file` and its options."""

    paths: list[str] = Field(default_factory=list, description="mesh/URDF/SDF files, folders of them, or .txt lists")
    up: Literal["z", "y"] = Field("z", description="the files' up axis")
    scale: float = Field(1.0, gt=0, description="file units to metres")
    floor: float | None = Field(None, description="floor height in metres after scaling; None = detect")
    obstacle_min: float = Field(0.1, ge=0, description="parts lower than this above the floor are drivable")
    obstacle_max: float = Field(1.0, gt=0, description="parts higher than this above the floor overhang the robot")
    distance_range: tuple[float, float] = Field((4.0, 10.0), description="start-goal geodesic range, metres")
    episodes: int | None = Field(None, ge=1, description="data build: expert episodes per file; None = "
                                 "data.episodes_per_scene")

    @model_validator(mode="after")
    def _check(self) -> "SceneFileConfig":
        if self.obstacle_max <= self.obstacle_min:
            raise ValueError(f"obstacle_max {self.obstacle_max} must be above obstacle_min {self.obstacle_min}")
        lo, hi = self.distance_range
        if not 0 < lo < hi:
            raise ValueError(f"distance_range {lo}, {hi} must satisfy 0 < low < high")
        return self


class ClusterConfig(Section):
    """Where the episode-parallel steps run (`data build`, `data aggregate`, `eval`; navcmpo.cluster): processes
    of this machine (`local`) or tasks on a Ray cluster (`ray`, the `ray` extra). Either gives the same arrays
    and records for the same seed and config; `workers` of each step is how many run at once."""

    backend: Literal["local", "ray"] = "local"
    address: str | None = Field(None, description="ray: the cluster to join (what `ray start --head` prints, "
                                "or auto for the one this machine joined); None = start a local Ray with this "
                                "machine's cores")
    max_retries: int = Field(3, ge=0, description="ray: times a task is run again after its worker process or "
                             "node died (a task that raises is not retried: the run fails naming its scene)")
    local_cpus: int | None = Field(None, ge=1, description="ray without an address: the CPUs of the local Ray "
                                   "(None = this machine's cores)")

    @model_validator(mode="after")
    def _check(self) -> "ClusterConfig":
        if self.address and self.backend != "ray":
            raise ValueError(f"address {self.address!r} is a Ray cluster's; set backend ray (--backend ray)")
        return self


class ProfileConfig(Section):
    """`navcmpo profile`: latency of one planning step."""

    repeats: int = Field(20, ge=1)
    warmup: int = Field(3, ge=0)
    device: str = "cpu"
    batch: int = Field(1, ge=1, description="observations planned at once (1 = one robot)")
    threads: int | None = Field(None, ge=1, description="torch intra-op threads; None = torch's default")


class NavcmpoConfig(Section):
    preset: str = "default"
    seed: int = 0
    sim: SimConfig = Field(default_factory=SimConfig)
    data: DataBuildConfig = Field(default_factory=DataBuildConfig)
    labels: LabelConfig = Field(default_factory=LabelConfig)
    model: ModelConfig = Field(default_factory=ModelConfig)
    generator: GeneratorConfig = Field(default_factory=GeneratorConfig)
    stage1: Stage1Config = Field(default_factory=Stage1Config)
    stage2: Stage2Config = Field(default_factory=Stage2Config)
    plan: PlanConfig = Field(default_factory=PlanConfig)
    aggregate: AggregateConfig = Field(default_factory=AggregateConfig)
    quickstart: QuickstartConfig = Field(default_factory=QuickstartConfig)
    reproduce: ReproduceConfig = Field(default_factory=ReproduceConfig)
    eval: EvalConfig = Field(default_factory=EvalConfig)
    profile: ProfileConfig = Field(default_factory=ProfileConfig)
    scene_files: SceneFileConfig = Field(default_factory=SceneFileConfig)
    cluster: ClusterConfig = Field(default_factory=ClusterConfig)

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json")

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)


def _check_names(what: str, given: list[str], valid: tuple[str, ...]) -> None:
    for name in given:
        if name not in valid:
            raise ValueError(f"unknown {what} {name!r}; valid: {', '.join(valid)}")


def check_families(names, *, allow_all: bool = True, allow_custom: bool = False) -> list[str]:
    """Scene family names from a user (blanks stripped; `all` = every family unless `allow_all` is off;
    repeats dropped, order kept). An unknown name or none at all is a one-line NavcmpoError listing the valid names.
    `custom` (scenes from files) is valid only with `allow_custom`: it is no generated family."""
    from navcmpo.errors import NavcmpoError

    names = [n.strip() for n in names if n.strip()]
    if CUSTOM in names and not allow_custom:
        raise NavcmpoError("scene family custom is not generated: its scenes come from files (--scene-file)")
    valid = (*FAMILIES, *((CUSTOM,) if allow_custom else ()), *(("all",) if allow_all else ()))
    try:
        _check_names("scene family", names, valid)
    except ValueError as exc:
        raise NavcmpoError(str(exc)) from None
    out: list[str] = []
    for name in names:
        out += [n for n in (FAMILIES if name == "all" else (name,)) if n not in out]
    if not out:
        raise NavcmpoError(f"no scene family given; valid: {', '.join(valid)}")
    return out


def _deep_merge(base: dict, update: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def _read_yaml(path: Path) -> dict:
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist; pass an existing YAML file")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {path} is not valid YAML: {exc}".splitlines()[0]) from exc
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping, found {type(data).__name__}")
    return data


def parse_override(text: str) -> dict:
    """`stage1.lr=3e-4` -> {"stage1": {"lr": 0.0003}} (the value is parsed as YAML)."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"override {text!r} is not KEY=VALUE; write e.g. stage1.lr=3e-4")
    value = yaml.safe_load(raw) if raw.strip() else None
    out: dict = {}
    node = out
    parts = key.strip().split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value
    return out


def load_config(
    preset: str | None = None,
    config_file: str | Path | None = None,
    overrides: list[str] | None = None,
    values: dict | None = None,
) -> NavcmpoConfig:
    """Resolve preset -> file -> dotted overrides -> `values` (nested dict, e.g. from CLI options).

    `preset` given here wins over a `preset:` key in the file; with neither, `default`.
    """
    file_data = _read_yaml(Path(config_file)) if config_file else {}
    name = preset or file_data.get("preset") or "default"
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; valid: {', '.join(PRESETS)}")
    data = _read_yaml(PRESET_DIR / f"{name}.yaml")
    data = _deep_merge(data, file_data)
    for text in overrides or []:
        data = _deep_merge(data, parse_override(text))
    data = _deep_merge(data, values or {})
    data["preset"] = name
    return _validated(data, "invalid config value")


def config_from_dict(data: dict) -> NavcmpoConfig:
    """Rebuild a config stored in an artifact or checkpoint."""
    return _validated(data, "stored config is invalid")


def _validated(data: dict, what: str) -> NavcmpoConfig:
    """The config of `data`; a one-line ConfigError "<what> at <key>: <reason>" otherwise."""
    try:
        return NavcmpoConfig.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err["loc"]) or "config"
        raise ConfigError(f"{what} at {where}: {err['msg']}") from exc
