"""`navcmpo reproduce` on the tiny preset, shrunk further: the whole chain writes its tables and figures, a killed
run resumes without redoing finished steps, bad input is one line and exit 2."""

import numpy as np
import pytest
import zarr
from typer.testing import CliRunner

from navcmpo.artifacts import read_json
from navcmpo_cli.main import app

FAST = ["--preset", "tiny", "--set", "stage1.iters=3", "--set", "stage1.ckpt_every=3", "--set", "profile.repeats=1",
        "--set", "profile.warmup=0", "--set", "eval.episodes=1"]
PNG = b"\x89PNG\r\n\x1a\n"


def _episodes(path):
    from navcmpo.eval.results import read_results

    return [(r["family"], *np.round(r["start"], 4), *np.round(r["goal"], 4)) for r in read_results(path)[0]]


def test_reproduce_writes_the_tables_and_figures_of_two_methods(tmp_path):
    out = tmp_path / "rep"
    args = ["reproduce", "--out", str(out), *FAST, "--methods", "navcmp,mp1", "--stage2", "--set", "eval.episodes=2",
            "--set", "reproduce.sweep_steps=[1]"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    doc = read_json(out / "results.json", "navcmpo.reproduce")
    tables, cells = doc["tables"], doc["cells"]
    assert tables["main"] == ["navcmp", "mp1", "expert", "straight"]
    assert [n for n, _ in tables["ablations"]] == ["navcmp-noopp", "navcmp-nocgtr", "navcmp-k1"]
    assert [n for n, _ in tables["stage2"]] == ["navcmp-go2", "navcmpo-go2", "navcmpo-nobc-go2", "navcmpo-nocritic-go2"]
    # the same expert data and recipe for every variant, each round aggregated with the variant's own checkpoint
    for variant in ("navcmp", "mp1", "navcmp-noopp"):
        meta = read_json(out / f"ckpt_{variant}_r1" / "config.json", "navcmpo.checkpoint")
        assert meta["config"]["stage1"]["iters"] == 2 and meta["config"]["aggregate"]["rounds"] == 1
        parents = dict(zarr.open_group(str(out / f"agg_{variant}_r1.zarr"), mode="r").attrs)["parents"]
        assert [p["path"] for p in parents] == [str(out / "episodes.zarr"), str(out / f"ckpt_{variant}_r0")]
    opp = {v: read_json(out / f"ckpt_{v}_r0" / "config.json", "navcmpo.checkpoint")["config"]["stage1"]["opp"]
           for v in ("navcmp", "navcmp-noopp")}
    assert opp == {"navcmp": None, "navcmp-noopp": False}  # the trained ablation: OPP's loss switched off
    s2 = {n: read_json(out / f"ckpt_{n}_go2" / "config.json", "navcmpo.checkpoint")["config"]["stage2"]
          for n in ("navcmpo", "navcmpo-nobc", "navcmpo-nocritic")}
    assert [(c["bc"], c["critic_update"]) for c in s2.values()] == [(True, True), (False, True), (True, False)]
    # cells that plan identically share one evaluation: eta 0 is CGTR off, eta 0.4 is navcmp's own plan
    assert cells["navcmp_eta0"]["owner"] == "navcmp-nocgtr" and cells["navcmp_eta0.4"]["owner"] == "navcmp"
    assert not (out / "eval_navcmp_eta0.h5").exists()
    assert cells["navcmp-k1"]["summary"]["settings"]["candidates"] == 1
    assert cells["navcmp_steps1_nocgtr"]["summary"]["settings"]["steps"] == 1
    assert not cells["navcmp_steps1_nocgtr"]["summary"]["settings"]["cgtr"]
    # every dingo cell ran the same benchmark episodes (2 here), the Stage 2 cells go2's
    dingo = {c["file"] for c in cells.values() if c["robot"] is None}
    assert len({tuple(_episodes(out / f)) for f in dingo}) == 1 and len(_episodes(out / "eval_navcmp.h5")) == 2
    assert {cells[n]["summary"]["robot"] for n, _ in tables["stage2"]} == {"go2"}
    assert [p["name"] for p in doc["profile"]["policies"]] == [n for n, c in cells.items()
                                                               if c["learned"] and c["owner"] == n]
    for name in ("fig_steps.png", "fig_eta.png", "fig_latency.png"):
        assert (out / name).read_bytes()[:8] == PNG, name
    md = (out / "results.md").read_text()
    assert "Matched budget" in md and "same number of iterations" in md and "same DAgger rounds" in md
    assert doc["command"] in md and "Commit:" in md and "Machine:" in md and "![" in md
    for name in [*tables["main"], *(n for n, _ in tables["ablations"] + tables["stage2"])]:
        assert f"| {name}" in md, name
    # every table row has its header's cells, and each row's average SR / SPL sits under that header
    for table in md.split("\n\n"):
        lines = [ln for ln in table.splitlines() if ln.startswith("|")]
        if not lines:
            continue
        head = [h.strip() for h in lines[0].strip("|").split("|")]
        for ln in lines[2:]:
            row = [v.strip() for v in ln.strip("|").split("|")]
            assert len(row) == len(head), (head, row)
            if "Average SR / SPL" in head:
                avg = cells[row[0].split(" (")[0]]["summary"]["average"]
                assert row[head.index("Average SR / SPL")] == f"{100 * avg['sr']:.1f} / {100 * avg['spl']:.1f}", row
    # "better" only where the interval excludes 0, and each comparison's verdict is on its row
    assert len(doc["comparisons"]) == 2 + 3 + 3  # navcmp - mp1, - straight; 3 ablations; 3 Stage 2 pairs
    for c in doc["comparisons"]:
        want = (f"{c['a']} better" if c["lo"] > 0 else f"{c['b']} better" if c["hi"] < 0
                else "not distinguishable")
        rows = [ln for ln in md.splitlines() if f"[{100 * c['lo']:+.1f}, {100 * c['hi']:+.1f}]" in ln
                and (f"| {c['a']}" in ln or f"| {c['b']}" in ln)]
        assert rows and all(want in ln for ln in rows), (c, rows)
    assert md.count(" better |") == sum(c["lo"] > 0 or c["hi"] < 0 for c in doc["comparisons"])


def test_a_killed_reproduce_resumes_without_redoing_finished_steps(tmp_path, monkeypatch):
    import navcmpo.eval.benchmark as benchmark
    import navcmpo.quickstart as quickstart

    out = tmp_path / "rep"
    args = ["reproduce", "--out", str(out), *FAST, "--methods", "mp1,navcmp", "--set", "reproduce.ablations=false",
            "--set", "reproduce.sweep_steps=[]", "--set", "reproduce.sweep_eta=[]"]
    runner = CliRunner()
    train, evaluate = quickstart._train, benchmark.evaluate

    def killed_at_navcmp(cfg, *a, **k):  # the run is interrupted when navcmp's chain starts
        if cfg.generator.method == "navcmp":
            raise KeyboardInterrupt
        return train(cfg, *a, **k)

    monkeypatch.setattr(quickstart, "_train", killed_at_navcmp)
    assert runner.invoke(app, args).exit_code == 130
    assert (out / "ckpt_mp1_r1" / "model.safetensors").exists() and not (out / "ckpt_navcmp_r0").exists()
    mp1 = (out / "ckpt_mp1_r1" / "model.safetensors").stat().st_mtime_ns
    calls = []

    def killed_at_second_eval(*a, **k):  # and again during the evaluations
        calls.append(a[1])
        if len(calls) == 2:
            raise KeyboardInterrupt
        return evaluate(*a, **k)

    monkeypatch.setattr(quickstart, "_train", train)
    monkeypatch.setattr(benchmark, "evaluate", killed_at_second_eval)
    second = runner.invoke(app, args)
    assert second.exit_code == 130, second.output
    assert "ckpt_mp1_r1 has 2 iterations, kept" in second.output and "agg_mp1_r1.zarr exists, kept" in second.output
    assert (out / "eval_mp1.json").exists() and not (out / "eval_navcmp.json").exists()
    assert not (out / "results.json").exists()
    first_eval = (out / "eval_mp1.h5").stat().st_mtime_ns
    monkeypatch.setattr(benchmark, "evaluate", evaluate)
    calls.clear()
    third = runner.invoke(app, args)
    assert third.exit_code == 0, third.output
    # build, labels, 2 x (r0, aggregate, its labels, r1) and mp1's evaluation kept; navcmp, expert, straight run
    assert third.output.count("kept") == 11, third.output
    assert (out / "ckpt_mp1_r1" / "model.safetensors").stat().st_mtime_ns == mp1
    assert (out / "eval_mp1.h5").stat().st_mtime_ns == first_eval
    doc = read_json(out / "results.json", "navcmpo.reproduce")
    assert doc["tables"]["main"] == ["mp1", "navcmp", "expert", "straight"] and not doc["tables"]["ablations"]
    assert "fig_latency.png" in (out / "results.md").read_text()
    again = runner.invoke(app, args)
    assert again.exit_code == 0 and again.output.count("kept") == 11 + 3 + 1  # every step, the profile too


@pytest.mark.parametrize("bad, message", [
    (["--methods", "navcmp,foo"], "unknown foo"),
    (["--methods", " , "], "empty list"),
    (["--budget", "medium"], "--budget 'medium': unknown"),
    (["--budget", "full", "--preset", "tiny"], "--budget full is the paper preset"),
    (["--preset", "tiny", "--set", "reproduce.methods=[navcmp, nope]"], "unknown method 'nope'"),
    (["--preset", "tiny", "--workers", "0"], "reproduce.workers"),
])
def test_reproduce_refuses_bad_input_in_one_line(tmp_path, bad, message):
    out = tmp_path / "rep"
    result = CliRunner().invoke(app, ["reproduce", "--out", str(out), *bad])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], result.output
    assert not out.exists()


def test_a_kept_evaluation_made_with_other_settings_is_refused(tmp_path):
    out = tmp_path / "rep"
    args = ["reproduce", "--out", str(out), *FAST, "--methods", "mp1"]  # no navcmp: no ablations, no sweeps
    runner = CliRunner()
    assert runner.invoke(app, args).exit_code == 0
    result = runner.invoke(app, [*args, "--set", "eval.episodes=2"])
    assert result.exit_code == 2 and "made with other settings: episodes_per_family 1 (wanted 2)" in result.output


def test_reproduce_trains_the_chains_in_parallel_with_the_cores_shared_out(tmp_path):
    import os

    out = tmp_path / "rep"
    result = CliRunner().invoke(app, ["reproduce", "--out", str(out), *FAST, "--methods", "mp1,flownav",
                                      "--workers", "2"])
    assert result.exit_code == 0, result.output
    assert "2 chains, 2 at a time" in result.output
    for method in ("mp1", "flownav"):
        assert f"[{method}] " in result.output  # each worker's lines name its chain
        s1 = read_json(out / f"ckpt_{method}_r1" / "config.json", "navcmpo.checkpoint")["config"]["stage1"]
        assert s1["threads"] == max(1, (os.cpu_count() or 1) // 2) and s1["iters"] == 2
    doc = read_json(out / "results.json", "navcmpo.reproduce")
    assert set(doc["seconds"]) >= {"train mp1 (parallel)", "train flownav (parallel)"}
