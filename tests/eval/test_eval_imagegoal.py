"""Image goals (`navcmpo eval --task imagegoal`): the env's goal view, the loader's image items, the policy's
image token, the evaluation and what is refused."""

import numpy as np
import pytest
from typer.testing import CliRunner

from navcmpo.config import load_config
from navcmpo.errors import NavcmpoError
from navcmpo_cli.main import app
from tests.eval.test_eval_episodes_runner import _wall_scene

runner = CliRunner()
KINDS = "model.goal_kinds=[point, none, image]"


@pytest.fixture(scope="module")
def image_ckpt(tmp_path_factory):
    """A random-weight tiny navcmp checkpoint trained (in its config) for point, no and image goals."""
    import torch

    from navcmpo.models.checkpoint import save_checkpoint
    from navcmpo.models.policy import build_policy
    from tests.synthetic import STATS

    cfg = load_config("tiny", overrides=[KINDS])
    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp("imagegoal") / "ckpt", build_policy(cfg, STATS).eval(), cfg, STATS)


def test_the_goal_image_is_the_view_from_the_goal_the_way_the_expert_arrives(tiny_cfg):
    from navcmpo.eval.agents import ExpertAgent
    from navcmpo.eval.benchmark import run_episode
    from navcmpo.eval.episodes import EpisodeSpec
    from navcmpo.sim.env import NavEnv

    spec = _wall_scene()  # the wall across x = 6 leaves its gap at the top: the expert reaches (9, 2) from above
    env = NavEnv(tiny_cfg, robot="dingo", family=spec.family, scene_seed=spec.seed)
    try:
        obs, _ = env.reset(options={"spec": spec, "start": np.array([3.0, 2.0, 0.0]), "goal": np.array([9.0, 2.0]),
                                    "task": "imagegoal"})
        view = env.goal_view_pose()
        rendered, _ = env.renderer.render(view, env.robot, 0.0)
        ep = EpisodeSpec(0, "home", spec.seed, 0, (3.0, 2.0, 0.0), (9.0, 2.0), float("nan"), 5)
        record = run_episode(env, ExpertAgent(), ep, 300, scene_spec=spec, task="imagegoal")
        point, _ = env.reset(options={"spec": spec, "start": np.array([3.0, 2.0, 0.0]), "goal": np.array([9.0, 2.0])})
    finally:
        env.close()
    assert np.isnan(obs["goal"]).all() and obs["goal_image"].dtype == np.uint8
    assert obs["goal_image"].shape == (tiny_cfg.sim.image_height, tiny_cfg.sim.image_width, 3)
    assert np.array_equal(obs["goal_image"], rendered) and obs["goal_image"].std() > 0
    assert tuple(view[:2]) == (9.0, 2.0) and np.sin(view[2]) < -0.3  # facing down from the gap, not along x
    assert record["success"] and record["spl"] > 0  # it ends as a point-goal episode does
    assert "goal_image" not in point and np.isfinite(point["goal"]).all()


def test_image_items_show_a_later_frame_and_hide_its_point(labelled_tiny):
    import zarr

    from navcmpo.data.dataset import NavDataset
    from navcmpo.frames import world_to_robot

    cfg = load_config("tiny", overrides=[KINDS, "stage1.image_share=0.9", "stage1.nogoal_share=0.2"])
    ds = NavDataset(labelled_tiny, cfg)
    ds.reseed(0)
    items = ds.__getitems__(list(range(len(ds))))
    taken = np.array([np.isfinite(it["goal_image"].numpy()).all() for it in items])
    image = [it for it, t in zip(items, taken) if t]
    root = zarr.open_group(str(labelled_tiny), mode="r")
    rgb, poses = np.asarray(root["frames/rgb"][:]), np.asarray(root["frames/pose"][:])[:, :3]
    # only items with a later frame along the path take one: 0.9 of those not drawn without a goal (0.2)
    eligible = ds.later_lo < ds.later_hi
    assert not (taken & ~eligible).any() and 0.55 * eligible.sum() < taken.sum() < 0.85 * eligible.sum()
    nogoal = np.array([np.isnan(it["goal"].numpy()).all() for it in items]) & ~taken
    assert 0.1 * len(items) < nogoal.sum() < 0.3 * len(items)  # the no-goal share is stage1.nogoal_share
    for it in image:
        where = it["goal_world"].numpy()
        shown = int(np.argmin(np.linalg.norm(poses[:, :2] - where, axis=1)))
        assert np.array_equal(rgb[shown], it["goal_image"].numpy().astype(np.uint8))
        assert np.isnan(it["goal"].numpy()).all()
        assert it["goal_image_xy"].numpy() == pytest.approx(world_to_robot(where, it["pose"].numpy()), abs=1e-4)
    others = [it for it in items if not np.isfinite(it["goal_image"].numpy()).all()]
    assert all(np.isnan(it["goal_image"].numpy()).all() and np.isnan(it["goal_image_xy"].numpy()).all()
               for it in others)
    # without image goals the items carry no image keys
    plain = NavDataset(labelled_tiny, load_config("tiny"))
    plain.reseed(0)
    assert "goal_image" not in plain[0]


def test_image_near_draws_image_goals_from_the_last_metres_too(labelled_tiny):
    from navcmpo.data.dataset import NavDataset

    far = NavDataset(labelled_tiny, load_config("tiny", overrides=[KINDS]))
    near = NavDataset(labelled_tiny, load_config("tiny", overrides=[KINDS, "stage1.image_near=0.5"]))
    assert np.array_equal(far.image_lo, far.later_lo)  # unset: one trajectory horizon, as later point goals
    assert (near.image_lo <= far.later_lo).all() and (near.image_lo < far.later_lo).any()
    # items within a horizon of their episode's end now have image frames to draw
    assert ((near.image_lo < near.image_hi) & (far.later_lo >= far.later_hi)).any()
    near.reseed(0)
    ok = near.image_lo < near.image_hi
    items = np.flatnonzero(ok)
    taken, shown = near._later_frames(items, 1.0, image=True)
    assert taken.all() and (shown >= near.image_lo[items]).all() and (shown < near.image_hi[items]).all()


@pytest.mark.parametrize("kind", ["image", "pixel"])
def test_a_batch_mixing_a_goal_kind_and_point_goals_trains_every_weight_finitely(labelled_tiny, kind):
    import torch
    from torch.utils.data import default_collate

    from navcmpo.data.dataset import NavDataset
    from navcmpo.models.policy import build_policy
    from tests.synthetic import STATS

    cfg = load_config("tiny", overrides=[f"model.goal_kinds=[point, {kind}]", f"stage1.{kind}_share=0.5"])
    ds = NavDataset(labelled_tiny, cfg)
    ds.reseed(1)
    batch = default_collate(ds.__getitems__(list(range(0, len(ds), 3))[:32]))
    assert torch.isnan(batch["goal"]).any() and torch.isfinite(batch["goal"]).any()
    torch.manual_seed(0)
    policy = build_policy(cfg, STATS)
    loss, terms = policy.compute_loss(batch)
    loss.backward()
    assert np.isfinite(terms["loss"]) and terms["aux"] > 0
    grads = {n: p.grad for n, p in policy.named_parameters() if p.grad is not None}
    assert all(torch.isfinite(g).all() for g in grads.values())  # the hidden points' NaN reaches no gradient
    assert grads[f"{kind}_goal_enc.out.weight"].abs().sum() > 0 and grads["goal_embed.lin.weight"].abs().sum() > 0


def test_the_policy_plans_to_its_goal_image(image_ckpt, odometry_ckpt):
    import torch

    from navcmpo.models.checkpoint import load_policy
    from navcmpo.models.policy import NOGOAL_SHORT_PENALTY

    policy, cfg = load_policy(image_ckpt)
    h, w = cfg.sim.image_height, cfg.sim.image_width
    rng = np.random.default_rng(0)
    obs = {"rgb": rng.integers(0, 255, (2, cfg.sim.rgb_history, h, w, 3), dtype=np.uint8),
           "depth": np.full((2, h, w), 2.0, np.float32), "goal": np.full((2, 2), np.nan, np.float32),
           "goal_image": rng.integers(0, 255, (2, h, w, 3), dtype=np.uint8)}
    a = policy.plan(obs, seed=0)
    other = dict(obs, goal_image=obs["goal_image"][::-1].copy())
    b = policy.plan(other, seed=0)
    assert not np.allclose(a.trajectory[0], b.trajectory[0], atol=1e-6)  # the image is what it plans to
    none = policy.plan({k: v for k, v in obs.items() if k != "goal_image"}, seed=0)
    # NavDP's short-plan penalty is for no goal only, not for a goal given as an image
    assert (none.scores < NOGOAL_SHORT_PENALTY / 2).any() and (a.scores > NOGOAL_SHORT_PENALTY / 2).all()
    # a batch mixing kinds (as training does): each row as it plans alone
    mixed = dict(obs, goal=np.array([[np.nan, np.nan], [2.0, 0.5]], np.float32),
                 goal_image=np.concatenate([obs["goal_image"][:1].astype(np.float32), np.full((1, h, w, 3), np.nan,
                                                                                           np.float32)]))
    with torch.no_grad():
        cond = policy.encode_obs(mixed)
        alone = policy.encode_obs({k: v[:1] for k, v in obs.items()})
        point = policy.encode_obs({k: v[1:] for k, v in mixed.items() if k != "goal_image"})
    # 1e-4: batch sizes may round differently on another CPU; another goal kind differs by far more
    assert torch.allclose(cond.goal[:1], alone.goal, atol=1e-4) and torch.allclose(cond.goal[1:], point.goal, atol=1e-4)
    old, _ = load_policy(odometry_ckpt)  # trained for point goals only
    with pytest.raises(ValueError, match="not trained for image goals"):
        old.plan({**obs, "odom": np.zeros((2, old.cfg.sim.odometry, 3), np.float32)}, seed=0)


@pytest.mark.parametrize("kind", ["image", "pixel"])
def test_stage1_init_adds_a_goal_kind_to_a_point_goal_checkpoint(labelled_tiny, tmp_path, kind):
    """Only the new kind's encoder and the no-goal token start fresh; every other weight is the init's."""
    from navcmpo.models.checkpoint import load_policy
    from navcmpo.train.stage1 import train_stage1
    from tests.train.test_stage1_train import _assert_weights, _cfg

    first = train_stage1(_cfg("navcmp", "stage1.iters=1"), labelled_tiny, tmp_path / "a", progress=False)
    second = train_stage1(_cfg("navcmp", "stage1.iters=1", "stage1.lr=1e-12", f"model.goal_kinds=[point, none, {kind}]"),
                          labelled_tiny, tmp_path / "b", init=first, progress=False)
    a, _ = load_policy(first)
    b, cfg = load_policy(second)
    encoder = f"{kind}_goal_enc"
    assert cfg.model.goal_kinds == ["point", "none", kind] and getattr(b, encoder) is not None
    new = ("goal_embed.none_token", f"{encoder}.")
    _assert_weights({k: v for k, v in b.state_dict().items() if not k.startswith(new)}, a.state_dict())


def test_eval_imagegoal_runs_and_refuses_what_cannot_plan_to_images(tmp_path, image_ckpt, odometry_ckpt):
    from navcmpo.artifacts import read_json
    from navcmpo.eval.benchmark import prepare_benchmark
    from navcmpo.eval.results import read_results

    out = tmp_path / "image.h5"
    result = runner.invoke(app, ["eval", "--task", "imagegoal", "--policy", str(image_ckpt), "--preset", "tiny",
                                 "--scene", "cluttered-easy", "--episodes", "2", "--out", str(out)])
    assert result.exit_code == 0, result.output
    summary = read_json(tmp_path / "image.json", "navcmpo.eval_summary")
    records, attrs = read_results(out)
    assert summary["task"] == attrs["task"] == "imagegoal" and len(records) == 2
    assert all(r["termination"] in ("success", "stuck", "timeout") and "area_m2" not in r for r in records)
    cfg = load_config("tiny", overrides=["eval.task=imagegoal"])
    with pytest.raises(NavcmpoError, match=r"not trained for image goals .*goal_kinds=\[point, none, image\]"):
        prepare_benchmark(cfg, str(odometry_ckpt))
    onnx = cfg.model_copy(update={"eval": cfg.eval.model_copy(update={"runtime": "onnx"})})
    with pytest.raises(NavcmpoError, match="use --runtime torch"):  # before it asks for an export
        prepare_benchmark(onnx, str(image_ckpt))
    from navcmpo.eval.benchmark import check_task

    with pytest.raises(NavcmpoError, match="serve the checkpoint with --runtime torch"):  # a server on ONNX
        check_task("imagegoal", "http://robot:8888", None, {"plans_images": False})
    expert = prepare_benchmark(cfg, "expert")  # the privileged planner knows the goal: the upper bound
    assert expert.meta["evaluation_key"] != prepare_benchmark(load_config("tiny"), "expert").meta["evaluation_key"]


def test_imagegoal_over_http_reproduces_the_in_process_records(image_ckpt):
    from navcmpo.eval.benchmark import run_benchmark
    from navcmpo.serve import load_service
    from navcmpo.serve.app import BackgroundServer, create_app
    from tests.eval.test_eval_http import SHORT, _comparable

    cfg = load_config("tiny", values={**SHORT, "eval": {**SHORT["eval"], "task": "imagegoal"}})
    ref = run_benchmark(cfg, str(image_ckpt))
    with BackgroundServer(create_app(load_service(image_ckpt)), "127.0.0.1", 0) as srv:
        served = run_benchmark(cfg, f"{srv.url}/?codec=lossless")  # the agent posts /imagegoal_step
    assert [_comparable(r) for r in served.records] == [_comparable(r) for r in ref.records]
    assert ref.meta["task"] == served.meta["task"] == "imagegoal"
