"""The quickstart chain on the tiny preset, shrunk further: every step runs, a rerun keeps them all."""

from typer.testing import CliRunner

from navcmpo.artifacts import read_json

from navcmpo_cli.main import app

FAST = ["--preset", "tiny", "--set", "stage1.iters=3", "--set", "stage1.ckpt_every=3", "--set", "eval.episodes=1",
        "--set", "profile.repeats=1", "--set", "profile.warmup=0", "--set", "aggregate.round_critic_samples=1"]


def test_quickstart_runs_and_resumes(tmp_path):
    runner = CliRunner()
    out = tmp_path / "qs"
    args = [*FAST, "--set", "model.goal_kinds=[point, none, image, pixel]"]  # no-goal, image- and pixel-goal rows too
    result = runner.invoke(app, ["quickstart", "--out", str(out), *args])
    assert result.exit_code == 0, result.output
    for name in ["episodes.zarr/labels", "ckpt_navcmp_r0/model.safetensors", "agg_navcmp_r1.zarr/labels",
                 "ckpt_navcmp_r1/model.safetensors", "eval_navcmp.h5", "eval_expert.json", "eval_straight.json",
                 "ckpt_navcmpo_go2/model.safetensors", "eval_navcmp-go2.json", "eval_navcmpo-go2.json", "profile.json"]:
        assert (out / name).exists(), name
    assert "expert" in result.output and "straight" in result.output
    results = read_json(out / "results.json", "navcmpo.quickstart")
    summaries = results["summaries"]
    assert set(summaries) == {"navcmp", "expert", "straight", "navcmp-go2", "navcmpo-go2", "navcmp-nogoal",
                              "straight-nogoal", "random-turn-nogoal", "navcmp-imagegoal", "random-turn-imagegoal",
                              "navcmp-pixelgoal", "random-turn-pixelgoal"} \
        and results["preset"] == "tiny"
    assert summaries["navcmp-imagegoal"]["task"] == "imagegoal" and summaries["navcmp-pixelgoal"]["task"] == "pixelgoal"
    nogoal = summaries["navcmp-nogoal"]
    assert nogoal["task"] == "nogoal" and nogoal["policy"] == str(out / "ckpt_navcmp_r1") and nogoal["average"]["area_m2"] > 0
    assert summaries["navcmp"]["policy"] == str(out / "ckpt_navcmp_r1")  # the last round is evaluated
    # the rounds' critic also learns on generated samples (aggregate.round_critic_samples), round 0's does not
    trained = {r: read_json(out / f"ckpt_navcmp_r{r}" / "config.json", "navcmpo.checkpoint")["config"]["stage1"]
               for r in (0, 1)}
    assert (trained[0]["critic_samples"], trained[1]["critic_samples"]) == (0, 1), trained
    assert "critic_samples" in (out / "ckpt_navcmp_r1" / "metrics.jsonl").read_text()
    # the go2 pair: the same Stage 1 checkpoint on go2, then its Stage 2 fine-tune there, on the same episodes
    assert summaries["navcmp-go2"]["policy"] == str(out / "ckpt_navcmp_r1") and summaries["navcmp-go2"]["robot"] == "go2"
    assert summaries["navcmpo-go2"]["method"] == "navcmpo" and summaries["navcmpo-go2"]["robot"] == "go2"
    assert summaries["navcmpo-go2"]["parents"][0]["path"] == str(out / "ckpt_navcmpo_go2")
    _check_report(out, runner)
    again = runner.invoke(app, ["quickstart", "--out", str(out), *args])
    assert again.exit_code == 0, again.output
    assert again.output.count("kept") == 20
    changed = runner.invoke(app, ["quickstart", "--out", str(out), *args, "--set", "seed=5"])
    assert changed.exit_code == 2 and "another preset or data config" in changed.output
    # a kept checkpoint is kept only for the network it was trained as (the data store alone does not say)
    net = runner.invoke(app, ["quickstart", "--out", str(out), *args, "--set", "model.decoder_layers=5"])
    assert net.exit_code == 2 and "ckpt_navcmp_r0 was trained with another model config" in net.output, net.output
    # a kept evaluation is kept only where it is the same evaluation (policy, episodes, planner settings)
    other_plan = runner.invoke(app, ["quickstart", "--out", str(out), *args, "--set", "eval.episodes=2"])
    assert other_plan.exit_code == 2 and "made with other settings: episodes_per_family 1 (wanted 2)" in other_plan.output


def _check_report(out, runner):
    """report.md: every section, every image a PNG beside it under a relative link; `navcmpo report` rewrites it."""
    from tests.markdown import link_errors, links

    text = (out / "report.md").read_text()
    for heading in ("## Results", "## Learning curve of the navcmp DAgger rounds", "## Episodes: a success and a",
                    "## go2: Stage 1 against its Stage 2 fine-tune", "## Planning latency", "## No goal: exploration",
                    "## Image goals", "## Pixel goals"):
        assert heading in text, heading
    images = [t for t in links(text) if t.endswith(".png")]
    assert {"report/rounds_navcmp.png", "report/latency.png", "report/stage2_go2.png"} <= set(images)
    assert any(t.startswith("report/episode_") for t in images) and link_errors(out / "report.md") == []
    assert all((out / t).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for t in images)
    assert "| navcmp | " in text and "| navcmpo-go2 | " in text and "Paired over the same 1 episodes" in text
    assert "| navcmp-imagegoal | " in text and "| random-turn-imagegoal | " in text
    assert "| navcmp-pixelgoal | " in text and "| random-turn-pixelgoal | " in text
    assert "| random-turn-nogoal | " in text and "navcmp-nogoal: area " in text and "over 1 starts" in text
    (out / "report.md").unlink()
    rewritten = runner.invoke(app, ["report", str(out)])
    assert rewritten.exit_code == 0, rewritten.output
    assert (out / "report.md").read_text() == text
    missing = runner.invoke(app, ["report", str(out / "ckpt_navcmp_r0")])
    assert missing.exit_code == 2 and "has no results.json" in missing.output


def test_a_store_from_before_a_new_sim_key_is_kept_only_where_the_key_has_its_old_default(tmp_path):
    import pytest
    import zarr

    from navcmpo.config import load_config
    from navcmpo.errors import NavcmpoError
    from navcmpo.quickstart import _check_same_recipe

    procedural = load_config("default")
    stored = procedural.to_dict()
    del stored["scene_files"]["episodes"]  # the default preset's 96 now; the store has no files, so it is kept
    zarr.open_group(str(tmp_path / "p.zarr"), mode="w").attrs["config"] = stored
    _check_same_recipe(procedural, tmp_path / "p.zarr")
    cfg = load_config("tiny")
    stored = cfg.to_dict()
    del stored["sim"]["expert_margin"]  # as written by a version before the key
    zarr.open_group(str(tmp_path / "e.zarr"), mode="w").attrs["config"] = stored
    _check_same_recipe(cfg, tmp_path / "e.zarr")  # built with the margin that is still the default: kept
    with pytest.raises(NavcmpoError, match="another preset or data config"):
        _check_same_recipe(load_config("tiny", overrides=["sim.expert_margin=0.2"]), tmp_path / "e.zarr")


def test_quickstart_on_scene_files_holds_out_routes_and_buildings(tmp_path, labelled_tiny):
    import numpy as np
    import zarr

    from navcmpo.artifacts import open_zarr, parent_ref
    from navcmpo.config import load_config
    from navcmpo.eval.results import read_results
    from navcmpo.models.checkpoint import save_checkpoint
    from navcmpo.models.policy import build_policy
    from tests.sim.rooms import write_room
    from tests.train.conftest import STATS

    runner = CliRunner()
    cfg = load_config("tiny")
    trained_on = [parent_ref(str(labelled_tiny), dict(open_zarr(labelled_tiny, "navcmpo.episodes").attrs))]
    init = save_checkpoint(tmp_path / "init", build_policy(cfg, STATS), cfg, STATS,  # random weights will do
                           parents=trained_on)
    a, b = write_room(tmp_path / "a.ply"), write_room(tmp_path / "b.ply", offset=(3.0, -2.0, 0.0))
    # the init's benchmark evaluation, made beside it by a plain `navcmpo eval` (as the procedural quickstart makes
    # one of its last checkpoint): the chain copies it instead of running it again
    earlier = runner.invoke(app, ["eval", "--policy", str(init), "--preset", "tiny", "--set", "eval.episodes=1",
                                  "--out", str(tmp_path / "eval_navcmp.h5")])
    assert earlier.exit_code == 0, earlier.output
    out = tmp_path / "qs"
    args = ["quickstart", "--out", str(out), *FAST, "--set", "quickstart.route_episodes=2", "--init", str(init),
            "--scene-file", str(a), "--scene-file", str(b), "--mix-families"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert f"[eval] init: {tmp_path / 'eval_navcmp.json'} is the same evaluation" in result.output
    assert (out / "eval_init.h5").read_bytes() == (tmp_path / "eval_navcmp.h5").read_bytes()
    results = read_json(out / "results.json", "navcmpo.quickstart")
    assert results["scene_files"] == {"train": [str(a)], "held_out": [str(b)], "init": str(init)}
    assert set(results["summaries"]) == {f"{p}-{s}" for p in ("navcmp", "init", "expert", "straight")
                                         for s in ("routes", "buildings")} | {"navcmp", "init"}
    assert results["summaries"]["navcmp"]["families"].keys() == {"cluttered-easy"}  # the benchmark, no files
    assert results["summaries"]["init-routes"]["policy"] == str(init)  # what the fine-tune started from
    assert not (out / "ckpt_navcmp_r0").exists()  # the init is round 0's checkpoint: round 1 drives it
    blend = read_json(out / "ckpt_navcmp_blend" / "config.json", "navcmpo.checkpoint")  # what navcmp is evaluated as
    assert results["summaries"]["navcmp-routes"]["policy"] == str(out / "ckpt_navcmp_blend")
    assert blend["blend"] == {"init_share": 0.25} and [p["path"] for p in blend["parents"]] == [
        str(out / "ckpt_navcmp_r1"), str(init)]
    r1 = read_json(out / "ckpt_navcmp_r1" / "config.json", "navcmpo.checkpoint")
    assert any(p["path"] == str(init) for p in r1["parents"]) and r1["config"]["stage1"]["iters"] == 2  # a round
    store = zarr.open_group(str(out / "agg_navcmp_r1.zarr"), mode="r")
    families = [dict(store[f"scenes/{k}"].attrs)["family"] for k in range(2)]
    assert families == ["cluttered-easy", "custom"]  # --mix-families: the init's store's scene, then the file
    base, built = zarr.open_group(str(labelled_tiny), mode="r"), zarr.open_group(str(out / "episodes.zarr"), mode="r")
    n = base["frames/pose"].shape[0]  # the init's own episodes are replayed, the file's expert episodes follow
    assert np.array_equal(built["frames/pose"][:n], base["frames/pose"][:]) and built["frames/pose"].shape[0] > n
    assert dict(built.attrs)["parents"][0]["path"] == str(labelled_tiny)
    beta = store["episodes/beta"][:]
    assert (store["episodes/scene"][:][beta < 1] == 1).all()  # the rounds drove in the file only
    routes, _ = read_results(out / "eval_navcmp-routes.h5")
    buildings, _ = read_results(out / "eval_expert-buildings.h5")
    assert {r["scene_name"] for r in routes} == {"a.ply"} and {r["scene_name"] for r in buildings} == {"b.ply"}
    # held-out routes: no start-goal pair of the evaluation is one that training drove (within 0.25 m)
    custom = store["episodes/scene"][:] == 1
    trained = np.c_[store["episodes/start"][:][custom][:, :2], store["episodes/goal"][:][custom]]
    for r in routes:
        pair = np.r_[r["start"][:2], r["goal"]]
        assert np.abs(trained - pair).max(axis=1).min() > 0.25
    again = runner.invoke(app, args)
    assert again.exit_code == 0 and again.output.count("kept") == 16, again.output
    share = runner.invoke(app, [*args, "--set", "quickstart.init_share=0.5"])  # the kept blend is another share's
    assert share.exit_code == 2 and "not quickstart.init_share 0.5" in share.output, share.output
    other = runner.invoke(app, [*args, "--methods", "navdp"])
    assert other.exit_code == 2 and "pass --methods navcmp" in other.output
    stranger = save_checkpoint(tmp_path / "stranger", build_policy(cfg, STATS), cfg, STATS)  # no store named
    fresh = [a if a != str(init) else str(stranger) for a in args]
    refused = runner.invoke(app, [*fresh, "--out", str(tmp_path / "qs2")])
    assert refused.exit_code == 2 and "quickstart.replay_init=false" in refused.output, refused.output
    assert not (tmp_path / "qs2" / "episodes.zarr").exists()


def test_quickstart_on_a_scene_file_without_free_floor_stops_before_building(tmp_path):
    from tests.sim.rooms import write_room

    room = write_room(tmp_path / "room.ply")
    out = tmp_path / "qs"
    result = CliRunner().invoke(app, ["quickstart", "--out", str(out), *FAST, "--scene-file", str(room),
                                      "--scale", "0.05"])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and ("no free floor" in lines[0] or "largest free region" in lines[0]), result.output
    assert not (out / "episodes.zarr").exists() and not (out / "episodes.zarr.partial").exists()


def test_an_init_finds_its_training_store_from_any_directory(tiny_store, tmp_path, monkeypatch):
    """A checkpoint records its store relative to the folder it was trained in; from elsewhere the store is found
    through the checkpoint's own folders, and a store that changed is still refused."""
    import shutil

    import pytest

    from navcmpo.artifacts import open_zarr
    from navcmpo.config import load_config
    from navcmpo.errors import NavcmpoError
    from navcmpo.models.checkpoint import save_checkpoint
    from navcmpo.models.policy import build_policy
    from navcmpo.quickstart import init_store
    from tests.synthetic import STATS

    shutil.copytree(tiny_store, tmp_path / "runs" / "qs" / "episodes.zarr")
    store_id = dict(open_zarr(tiny_store, "navcmpo.episodes").attrs)["id"]
    monkeypatch.chdir(tmp_path)  # where it was trained: the store named relative to here
    cfg = load_config("tiny")
    ref = {"path": "runs/qs/episodes.zarr", "schema": "navcmpo.episodes", "id": store_id}
    ckpt = save_checkpoint(tmp_path / "runs" / "qs" / "ckpt", build_policy(cfg, STATS), cfg, STATS, parents=[ref])
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    assert init_store(ckpt).resolve() == (tmp_path / "runs" / "qs" / "episodes.zarr").resolve()
    import zarr

    zarr.open_group(str(tmp_path / "runs" / "qs" / "episodes.zarr"), mode="r+").attrs["id"] = "another"
    with pytest.raises(NavcmpoError, match="missing or has changed"):
        init_store(ckpt)
