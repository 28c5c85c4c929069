"""The whole chain on one preset: build -> label -> train -> eval -> profile.

Every step writes its artifact under one output directory and is skipped when
that artifact is already complete, so an interrupted quickstart resumes where
it stopped (a partial episodes store or checkpoint is continued, not redone).

Layout of `out`:
  episodes.zarr            data build (+ labels group from data label)
  ckpt_<method>/           train stage1, one per method
  eval_<policy>.h5/.json   eval of each checkpoint, expert and straight
  profile.h5/.json         latency of the trained checkpoints and of navdp's 10 steps
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from navcmpo.artifacts import partial_path


@dataclass
class QuickstartReport:
    out: Path
    summaries: list[dict] = field(default_factory=list)
    profile: dict | None = None


def _say(log: Callable[[str], None] | None, text: str) -> None:
    if log is not None:
        log(text)


def _check_same_recipe(cfg, episodes: Path) -> None:
    """Keeping a finished step is only right when it was made from the same data config."""
    import zarr

    from navcmpo.artifacts.lineage import recipe_config
    from navcmpo.errors import NavcmpoError

    stored = dict(zarr.open_group(str(episodes), mode="r").attrs).get("config") or {}
    keys = ("seed", "sim", "data")
    if {k: recipe_config({k: stored.get(k)}) for k in keys} != {k: recipe_config({k: cfg.to_dict()[k]}) for k in keys}:
        raise NavcmpoError(f"{episodes} was built with another preset or data config; "
                           "rerun with the same options or choose a new --out")


def _build_and_label(cfg, episodes: Path, log) -> None:
    from navcmpo.data.build import build_dataset
    from navcmpo.data.labels import label_store

    if episodes.exists():
        _check_same_recipe(cfg, episodes)
        _say(log, f"[1/5] data build: {episodes} exists, kept")
    else:
        resume = partial_path(episodes).exists()
        _say(log, f"[1/5] data build -> {episodes}{' (resuming)' if resume else ''}")
        build_dataset(cfg, episodes, resume=resume)
    if (episodes / "labels").exists():
        _say(log, "[2/5] data label: labels exist, kept")
    else:
        _say(log, f"[2/5] data label -> {episodes}/labels")
        label_store(episodes, cfg, progress=True)


def _train(cfg, episodes: Path, ckpt: Path, log) -> None:
    from navcmpo.models.checkpoint import trained_iterations
    from navcmpo.train.stage1 import train_stage1

    done = trained_iterations(ckpt)
    resume = done is not None
    if resume and done >= cfg.stage1.iters:
        _say(log, f"[3/5] train stage1 {cfg.generator.method}: {ckpt} has {cfg.stage1.iters} iterations, kept")
        return
    _say(log, f"[3/5] train stage1 {cfg.generator.method} -> {ckpt}{' (resuming)' if resume else ''}")
    train_stage1(cfg, episodes, ckpt, resume=resume)


def _evaluate(cfg, policy: str, name: str, out: Path, log, progress) -> dict:
    from navcmpo.artifacts import read_json
    from navcmpo.eval.benchmark import evaluate

    h5, js = out / f"eval_{name}.h5", out / f"eval_{name}.json"
    if h5.exists() and js.exists():
        _say(log, f"[4/5] eval {name}: {js} exists, kept")
        return read_json(js, "navcmpo.eval_summary")
    _say(log, f"[4/5] eval {name} -> {h5}")
    summary, _ = evaluate(cfg, policy, out=h5, json_path=js, overwrite=True, progress=progress)
    return summary


def _profile(cfg, checkpoints: list[str], out: Path, log) -> dict:
    from navcmpo.artifacts import read_json
    from navcmpo.eval.profile import run_profile

    h5, js = out / "profile.h5", out / "profile.json"
    if h5.exists() and js.exists():
        _say(log, f"[5/5] profile: {js} exists, kept")
        return read_json(js, "navcmpo.profile")
    _say(log, f"[5/5] profile -> {h5}")
    return run_profile(cfg, checkpoints, ["navdp"], out=h5, json_path=js, overwrite=True)


def run_quickstart(cfg, out: str | Path, *, methods: tuple[str, ...] = ("navcmp",),
                   log: Callable[[str], None] | None = None, progress=None) -> QuickstartReport:
    """Run (or resume) the chain on `cfg`; returns the eval summaries and the profile."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    episodes = out / "episodes.zarr"
    _build_and_label(cfg, episodes, log)
    checkpoints = []
    for method in methods:
        mcfg = cfg.model_copy(update={"generator": cfg.generator.model_copy(update={"method": method})})
        ckpt = out / f"ckpt_{method}"
        _train(mcfg, episodes, ckpt, log)
        checkpoints.append(str(ckpt))
    report = QuickstartReport(out)
    for policy, name in [*zip(checkpoints, methods), ("expert", "expert"), ("straight", "straight")]:
        report.summaries.append(_evaluate(cfg, policy, name, out, log, progress))
    report.profile = _profile(cfg, checkpoints, out, log)
    return report
