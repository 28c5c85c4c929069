"""The whole chain on one preset: build -> label -> train -> [aggregate -> label -> train]* -> eval ->
[Stage 2 on another robot -> eval] -> profile.

Every step writes its artifact under one output directory and is skipped when
that artifact is already complete, so an interrupted quickstart resumes where
it stopped (a partial episodes store or checkpoint is continued, not redone).
The rounds (cfg.aggregate.rounds) are DAgger: the last checkpoint drives in
the training scenes, the expert labels what it visited, and the next
checkpoint starts from the last one's weights on the grown store.

Layout of `out`:
  episodes.zarr            data build (+ labels group from data label)
  ckpt_<method>_r0/        train stage1 on episodes.zarr, one per method
  agg_<method>_r<k>.zarr   round k's store: round k-1's plus its aggregated episodes (+ labels)
  ckpt_<method>_r<k>/      round k's checkpoint (train stage1 --init the previous one)
  eval_<policy>.h5/.json   eval of each method's last checkpoint, expert and straight
  ckpt_navcmpo_<robot>/    Stage 2 of the last navcmp checkpoint on cfg.stage2.robot (cfg.quickstart.stage2)
  eval_navcmp-<robot>.*    the navcmp checkpoint on that robot, before Stage 2; eval_navcmpo-<robot>.* after
  profile.h5/.json         latency of the trained checkpoints and of navdp's 10 steps
  results.json             navcmpo.quickstart: preset, minutes, every summary, the profile
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from navcmpo.artifacts import partial_path


RESULTS_KIND = "navcmpo.quickstart"


@dataclass
class QuickstartReport:
    out: Path
    summaries: list[dict] = field(default_factory=list)
    profile: dict | None = None
    names: list[str] = field(default_factory=list)  # the summaries' keys in results.json


def _say(log: Callable[[str], None] | None, text: str) -> None:
    if log is not None:
        log(text)


def _check_same_recipe(cfg, episodes: Path) -> None:
    """Keeping a finished step is only right when it was made from the same data config."""
    import zarr

    from navcmpo.artifacts.lineage import recipe_config
    from navcmpo.errors import NavcmpoError
    from navcmpo.models.checkpoint import stored_config

    # read as a checkpoint's config is: a key added since takes its default, the behaviour when the store was built
    stored = stored_config({"config": dict(zarr.open_group(str(episodes), mode="r").attrs).get("config") or {}},
                           episodes).to_dict()
    keys = ("seed", "sim", "data")
    if {k: recipe_config({k: stored[k]}) for k in keys} != {k: recipe_config({k: cfg.to_dict()[k]}) for k in keys}:
        raise NavcmpoError(f"{episodes} was built with another preset or data config; "
                           "rerun with the same options or choose a new --out")


def _build_and_label(cfg, episodes: Path, log) -> None:
    from navcmpo.data.build import build_dataset

    if episodes.exists():
        _check_same_recipe(cfg, episodes)
        _say(log, f"[data build] {episodes} exists, kept")
    else:
        resume = partial_path(episodes).exists()
        _say(log, f"[data build] -> {episodes}{' (resuming)' if resume else ''}")
        build_dataset(cfg, episodes, resume=resume)
    _label(cfg, episodes, log)


def _label(cfg, store: Path, log) -> None:
    from navcmpo.data.labels import label_store

    if (store / "labels").exists():
        _say(log, f"[data label] {store}/labels exist, kept")
    else:
        _say(log, f"[data label] -> {store}/labels")
        label_store(store, cfg, progress=True)


def _aggregate(cfg, store: Path, ckpt: Path, out: Path, beta: float, log) -> None:
    from navcmpo.train.aggregate import aggregate_store

    if out.exists():
        _say(log, f"[data aggregate] {out} exists, kept")
    else:
        resume = partial_path(out).exists()
        _say(log, f"[data aggregate] {ckpt} drives, beta {beta:g} -> {out}{' (resuming)' if resume else ''}")
        agg = cfg.aggregate.model_copy(update={"beta": beta})
        aggregate_store(cfg.model_copy(update={"aggregate": agg}), store, ckpt, out, resume=resume)
    _label(cfg, out, log)


def _resume(ckpt: Path, iters: int) -> bool | None:
    """None when the checkpoint `ckpt` already has `iters` iterations (kept), else whether a partial one resumes."""
    from navcmpo.models.checkpoint import trained_iterations

    done = trained_iterations(ckpt)
    return None if done is not None and done >= iters else done is not None


def _train(cfg, episodes: Path, ckpt: Path, log, init: Path | None = None) -> None:
    from navcmpo.train.stage1 import train_stage1

    resume = _resume(ckpt, cfg.stage1.iters)
    if resume is None:
        _say(log, f"[train stage1] {cfg.generator.method}: {ckpt} has {cfg.stage1.iters} iterations, kept")
        return
    _say(log, f"[train stage1] {cfg.generator.method} on {episodes.name} -> {ckpt}{' (resuming)' if resume else ''}")
    train_stage1(cfg, episodes, ckpt, resume=resume, init=init)


def _rounds(cfg, episodes: Path, out: Path, log) -> Path:
    """Train round 0 and the aggregation rounds of cfg.generator.method; returns the last checkpoint."""
    agg, method = cfg.aggregate, cfg.generator.method
    ckpt = out / f"ckpt_{method}_r0"
    _train(cfg, episodes, ckpt, log)
    store = episodes
    for k in range(1, agg.rounds + 1):
        nxt = out / f"agg_{method}_r{k}.zarr"
        _aggregate(cfg, store, ckpt, nxt, agg.beta * agg.beta_decay ** (k - 1), log)
        s1 = {"iters": agg.round_iters or cfg.stage1.iters}
        if agg.round_critic_samples is not None:
            s1["critic_samples"] = agg.round_critic_samples
        rcfg = cfg.model_copy(update={"stage1": cfg.stage1.model_copy(update=s1)})
        store, prev, ckpt = nxt, ckpt, out / f"ckpt_{method}_r{k}"
        _train(rcfg, store, ckpt, log, init=prev)
    return ckpt


def _evaluate(cfg, policy: str, name: str, out: Path, log, progress) -> dict:
    from navcmpo.artifacts import read_json
    from navcmpo.eval.benchmark import evaluate

    h5, js = out / f"eval_{name}.h5", out / f"eval_{name}.json"
    if h5.exists() and js.exists():
        _say(log, f"[eval] {name}: {js} exists, kept")
        return read_json(js, "navcmpo.eval_summary")
    _say(log, f"[eval] {name} -> {h5}")
    summary, _ = evaluate(cfg, policy, out=h5, json_path=js, overwrite=True, progress=progress)
    return summary


def _stage2(cfg, init: Path, ckpt: Path, log) -> None:
    from navcmpo.train.stage2 import train_stage2

    resume = _resume(ckpt, cfg.stage2.iters)
    if resume is None:
        _say(log, f"[train stage2] {ckpt} has {cfg.stage2.iters} iterations, kept")
        return
    _say(log, f"[train stage2] {init} on {cfg.stage2.robot} -> {ckpt}{' (resuming)' if resume else ''}")
    train_stage2(cfg, init, ckpt, resume=resume, overwrite=not resume)


def _adapt(cfg, navcmp: Path, out: Path, log, progress) -> list[tuple[str, dict]]:
    """Stage 1 navcmp on cfg.stage2.robot, its Stage 2 fine-tune there, and that checkpoint on the same episodes."""
    from navcmpo.train.stage2 import BEST

    robot = cfg.stage2.robot
    qs = cfg.quickstart
    ecfg = cfg.model_copy(update={"eval": cfg.eval.model_copy(update={
        "robot": robot, "episodes": qs.adapt_episodes or cfg.eval.episodes})})
    before = _evaluate(ecfg, str(navcmp), f"navcmp-{robot}", out, log, progress)
    ckpt = out / f"ckpt_navcmpo_{robot}"
    _stage2(cfg, navcmp, ckpt, log)
    best = ckpt / BEST  # the run's best-validating checkpoint (stage2.val_every), else its last
    after = _evaluate(ecfg, str(best if best.is_dir() else ckpt), f"navcmpo-{robot}", out, log, progress)
    return [(f"navcmp-{robot}", before), (f"navcmpo-{robot}", after)]


def _profile(cfg, checkpoints: list[str], out: Path, log) -> dict:
    from navcmpo.artifacts import read_json
    from navcmpo.eval.profile import run_profile

    h5, js = out / "profile.h5", out / "profile.json"
    if h5.exists() and js.exists():
        _say(log, f"[profile] {js} exists, kept")
        return read_json(js, "navcmpo.profile")
    _say(log, f"[profile] -> {h5}")
    return run_profile(cfg, checkpoints, ["navdp"], out=h5, json_path=js, overwrite=True)


def run_quickstart(cfg, out: str | Path, *, methods: tuple[str, ...] = ("navcmp",),
                   log: Callable[[str], None] | None = None, progress=None) -> QuickstartReport:
    """Run (or resume) the chain on `cfg`; returns the eval summaries and the profile, written to results.json."""
    from navcmpo.artifacts import write_json

    t0 = time.perf_counter()
    if log is not None:  # every step's line says when it started, so the log shows where the minutes went
        plain = log

        def log(text: str) -> None:
            elapsed = time.perf_counter() - t0
            plain(f"{int(elapsed // 60):02d}:{int(elapsed % 60):02d} {text}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    episodes = out / "episodes.zarr"
    _build_and_label(cfg, episodes, log)
    checkpoints = []
    for method in methods:
        mcfg = cfg.model_copy(update={"generator": cfg.generator.model_copy(update={"method": method})})
        checkpoints.append(str(_rounds(mcfg, episodes, out, log)))
    report = QuickstartReport(out)
    for policy, name in [*zip(checkpoints, methods), ("expert", "expert"), ("straight", "straight")]:
        report.summaries.append(_evaluate(cfg, policy, name, out, log, progress))
        report.names.append(name)
    if cfg.quickstart.stage2 and "navcmp" in methods:
        for name, summary in _adapt(cfg, Path(checkpoints[methods.index("navcmp")]), out, log, progress):
            report.names.append(name)
            report.summaries.append(summary)
    report.profile = _profile(cfg, checkpoints, out, log)
    write_json(out / "results.json", {
        "schema": RESULTS_KIND, "schema_version": 1, "preset": cfg.preset,
        "minutes": (time.perf_counter() - t0) / 60.0,  # this run's wall time (a resumed run counts its part)
        "summaries": dict(zip(report.names, report.summaries)), "profile": report.profile,
    }, overwrite=True)
    return report
