"""The whole chain on one preset: build -> label -> train -> [aggregate -> label -> train]* -> eval ->
[Stage 2 on another robot -> eval] -> profile; or, with scene files, the same chain in the user's buildings.

Every step writes its artifact under one output directory and is skipped when
that artifact is already complete, so an interrupted quickstart resumes where
it stopped (a partial episodes store or checkpoint is continued, not redone).
The rounds (cfg.aggregate.rounds) are DAgger: the last checkpoint drives in
the training scenes, the expert labels what it visited, and the next
checkpoint starts from the last one's weights on the grown store.

With scene files (cfg.scene_files.paths) the expert data is built in the
files (and in cfg.data.families' scenes, if any: `--mix-families`; with `init`, the store it was
trained on instead, copied: cfg.quickstart.replay_init), the last
quickstart.held_out_files files are held out as unseen buildings, the rounds
drive in the files' scenes only (unless cfg.aggregate.families is set, or
cfg.aggregate.file_share: that share of a round in the files, the rest in the
procedural scenes: 0.5 in the default preset), and
`init`, when given (a checkpoint, e.g. the procedural quickstart's), is round
0's checkpoint: round 1 drives it (no ckpt_<method>_r0). Evaluated: each trained checkpoint (and `init`)
on held-out routes of the training files (quickstart.route_episodes per
file, start-goal pairs from the benchmark's seeds, which training never
uses), on the held-out files, and on the procedural benchmark (cfg.eval; the init's is copied from the
folder it lies in when an evaluation there is the same one, navcmpo.eval.reuse);
expert and straight on the routes and held-out files. No Stage 2, no profile.

Layout of `out`:
  episodes.zarr            data build (+ labels group from data label)
  ckpt_<method>_r0/        train stage1 on episodes.zarr, one per method (none with `init`)
  agg_<method>_r<k>.zarr   round k's store: round k-1's plus its aggregated episodes (+ labels)
  ckpt_<method>_r<k>/      round k's checkpoint (train stage1 --init the previous one)
  ckpt_<method>_blend/     with `init`: the last round's weights blended with the init's (quickstart.init_share),
                           the checkpoint evaluated as <method>
  eval_<policy>.h5/.json   eval of each method's last checkpoint, expert and straight
  ckpt_navcmpo_<robot>/    Stage 2 of the last navcmp checkpoint on cfg.stage2.robot (cfg.quickstart.stage2)
  eval_navcmp-<robot>.*    the navcmp checkpoint on that robot, before Stage 2; eval_navcmpo-<robot>.* after
  profile.h5/.json         latency of the trained checkpoints and of navdp's 10 steps
  eval_<policy>-routes.*   with scene files: held-out routes of the training files (policy: a method, init,
  eval_<policy>-buildings.* expert, straight); the held-out files; eval_<method>.*, eval_init.*: the benchmark
  results.json             navcmpo.quickstart: preset, minutes, every summary, the profile, the scene files
  report.md, report/*.png  the report of all of it (navcmpo.eval.report), rewritten by every run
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


def elapsed_log(log: Callable[[str], None] | None, t0: float) -> Callable[[str], None] | None:
    """`log` with the minutes:seconds since `t0` before each line, so the log shows where the minutes went."""
    if log is None:
        return None

    def timed(text: str) -> None:
        elapsed = time.perf_counter() - t0
        log(f"{int(elapsed // 60):02d}:{int(elapsed % 60):02d} {text}")

    return timed


def _check_same_recipe(cfg, episodes: Path) -> None:
    """Keeping a finished step is only right when it was made from the same data config."""
    import zarr

    from navcmpo.artifacts.lineage import recipe_config
    from navcmpo.errors import NavcmpoError
    from navcmpo.models.checkpoint import stored_config

    # read as a checkpoint's config is: a key added since takes its default, the behaviour when the store was built
    stored = stored_config({"config": dict(zarr.open_group(str(episodes), mode="r").attrs).get("config") or {}},
                           episodes).to_dict()
    # scene_files shape the store only where it has files (a procedural store predates scene_files.episodes)
    keys = ("seed", "sim", "data", *(("scene_files",) if cfg.scene_files.paths else ()))
    if {k: recipe_config({k: stored[k]}) for k in keys} != {k: recipe_config({k: cfg.to_dict()[k]}) for k in keys}:
        raise NavcmpoError(f"{episodes} was built with another preset or data config; "
                           "rerun with the same options or choose a new --out")


def build_and_label(cfg, episodes: Path, log, base: Path | None = None) -> None:
    """data build (kept when complete, continued when partial, refused when made from another data config) + label;
    `base`: the store the build extends (build_dataset)."""
    from navcmpo.data.build import build_dataset

    if episodes.exists():
        _check_same_recipe(cfg, episodes)
        _say(log, f"[data build] {episodes} exists, kept")
    else:
        resume = partial_path(episodes).exists()
        _say(log, f"[data build] -> {episodes}{f' on a copy of {base}' if base else ''}{' (resuming)' if resume else ''}")
        build_dataset(cfg, episodes, base=base, resume=resume)
    _label(cfg, episodes, log)


def init_store(init: Path) -> Path:
    """The episodes store checkpoint `init` was trained on (its lineage's first), checked unchanged since."""
    from navcmpo.artifacts import open_zarr
    from navcmpo.artifacts.lineage import parent_candidates
    from navcmpo.errors import NavcmpoError
    from navcmpo.models.checkpoint import read_checkpoint_meta

    ref = next((p for p in read_checkpoint_meta(init)["parents"] if p.get("schema") == "navcmpo.episodes"), None)
    fix = "or --set quickstart.replay_init=false for fresh procedural expert episodes instead"
    if ref is None:
        raise NavcmpoError(f"--init {init} names no episodes store it was trained on; {fix}")
    for store in parent_candidates(ref, init):  # found from any directory; the id says it is the same store
        if store.is_dir() and dict(open_zarr(store, "navcmpo.episodes").attrs).get("id") == ref["id"]:
            return store
    raise NavcmpoError(f"--init {init} was trained on {ref['path']}, which is missing or has changed since (looked "
                       f"for it from here and from the checkpoint's folders); {fix}")


def _label(cfg, store: Path, log) -> None:
    from navcmpo.data.labels import label_store

    if (store / "labels").exists():
        _say(log, f"[data label] {store}/labels exist, kept")
    else:
        _say(log, f"[data label] -> {store}/labels")
        reused = label_store(store, cfg, progress=True)
        if reused:
            _say(log, f"[data label] {reused} frames' labels taken from the parent store, the new ones labelled")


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
    from navcmpo.train.stage1 import check_same_training, train_stage1

    resume = _resume(ckpt, cfg.stage1.iters)
    if resume is None:
        check_same_training(cfg, ckpt)
        _say(log, f"[train stage1] {cfg.generator.method}: {ckpt} has {cfg.stage1.iters} iterations, kept")
        return
    _say(log, f"[train stage1] {cfg.generator.method} on {episodes.name} -> {ckpt}{' (resuming)' if resume else ''}")
    train_stage1(cfg, episodes, ckpt, resume=resume, init=init)


def _round_config(cfg):
    """The Stage 1 settings of a fine-tune round (aggregate.round_iters, round_critic_samples)."""
    agg = cfg.aggregate
    s1 = {"iters": agg.round_iters or cfg.stage1.iters}
    if agg.round_critic_samples is not None:
        s1["critic_samples"] = agg.round_critic_samples
    return cfg.model_copy(update={"stage1": cfg.stage1.model_copy(update=s1)})


def train_rounds(cfg, episodes: Path, out: Path, log, init: Path | None = None, name: str | None = None) -> Path:
    """Train round 0 from scratch (or take `init` as round 0's checkpoint) and the aggregation rounds of
    cfg.generator.method; returns the last checkpoint. `name` (default: the method) names the artifacts,
    ckpt_<name>_r<k> and agg_<name>_r<k>.zarr, so that variants of one method have chains of their own.
    `init` is not fine-tuned on the expert store alone: that cost a trained checkpoint 30 points on
    validation episodes (82% -> 52%, CHANGELOG.md); round 1 drives it and trains on on-policy data too."""
    agg, method = cfg.aggregate, name or cfg.generator.method
    if init is None:
        ckpt = out / f"ckpt_{method}_r0"
        _train(cfg, episodes, ckpt, log)
    else:
        ckpt = init
    store = episodes
    for k in range(1, agg.rounds + 1):
        nxt = out / f"agg_{method}_r{k}.zarr"
        _aggregate(cfg, store, ckpt, nxt, agg.beta * agg.beta_decay ** (k - 1), log)
        store, prev, ckpt = nxt, ckpt, out / f"ckpt_{method}_r{k}"
        _train(_round_config(cfg), store, ckpt, log, init=prev)
    return ckpt


def blend_step(last: Path, init: Path, out: Path, share: float, log) -> Path:
    """`out`: the last round's weights blended with the init's, `share` the init's (kept when complete). On the
    development building's validation episodes the last round lost 6 points elsewhere, the blend at 0.5 4, at
    0.25 none (+4), with the routes' gain kept (80.0 and 82.5% against the init's 67.5%; CHANGELOG.md)."""
    from navcmpo.errors import NavcmpoError
    from navcmpo.models.checkpoint import blend_checkpoints, read_checkpoint_meta

    if (out / "config.json").is_file():
        kept = read_checkpoint_meta(out).get("blend", {}).get("init_share")
        if kept != share:  # its evaluations were made with it too: refuse, never report them as this share's
            raise NavcmpoError(f"{out} blends {kept} of the init, not quickstart.init_share {share}; "
                               "use a new --out or the share it was made with")
        _say(log, f"[blend] {out} exists, kept")
        return out
    _say(log, f"[blend] {last} with {share:g} of {init} -> {out}")
    return blend_checkpoints(out, last, init, share)


def evaluate_step(cfg, policy: str, name: str, out: Path, log, progress, plan: dict | None = None,
                  reuse: tuple[Path, ...] = ()) -> dict:
    """eval_<name>.h5/.json of `policy` planned with `plan` (NavPolicy.plan overrides); kept when both exist,
    copied from `reuse` (folders) where one of their evaluations is the same one (navcmpo.eval.reuse)."""
    from navcmpo.artifacts import read_json
    from navcmpo.eval.benchmark import evaluate

    from navcmpo.eval.benchmark import prepare_benchmark
    from navcmpo.sim.mesh_scenes import cache_root

    h5, js = out / f"eval_{name}.h5", out / f"eval_{name}.json"
    key = None
    if h5.exists() and js.exists():
        kept = read_json(js, "navcmpo.eval_summary")
        meta = prepare_benchmark(cfg, policy, plan=plan, scene_cache=cache_root(h5)).meta
        key = meta["evaluation_key"]
        if kept.get("evaluation_key") not in (None, key):  # never report one evaluation's episodes as another's
            from navcmpo.errors import NavcmpoError
            from navcmpo.eval.reuse import OUTCOME_SETTINGS

            now = {**{k: meta["settings"].get(k) for k in OUTCOME_SETTINGS}, "robot": meta["robot"], "seed": meta["seed"]}
            then = {**{k: kept.get("settings", {}).get(k) for k in OUTCOME_SETTINGS}, "robot": kept.get("robot"),
                    "seed": kept.get("seed")}
            diff = ", ".join(f"{k} {then[k]} (wanted {now[k]})" for k in now if now[k] != then[k])
            raise NavcmpoError(f"{js} was made with other settings: {diff or 'another policy or simulator'}; use a "
                               f"new --out, or delete eval_{name}.* to evaluate it again")
        _say(log, f"[eval] {name}: {js} exists, kept")
        return kept
    if reuse:
        from navcmpo.eval.reuse import copy_evaluation, reusable_evaluation

        key = key or prepare_benchmark(cfg, policy, plan=plan, scene_cache=cache_root(h5)).meta["evaluation_key"]
        found = reusable_evaluation(key, reuse)
        if found is not None:
            _say(log, f"[eval] {name}: {found} is the same evaluation (policy, episodes, settings), copied")
            return copy_evaluation(found, h5, js)
    _say(log, f"[eval] {name} -> {h5}")
    summary, _ = evaluate(cfg, policy, plan, out=h5, json_path=js, overwrite=True,
                          progress=progress or _episode_progress(f"eval {name}"))
    return summary


def _episode_progress(desc: str):
    """An eval progress callback that draws a bar counting episodes."""
    from navcmpo.data.build import episode_bar

    bar = None

    def update(record: dict, done: int, total: int) -> None:
        nonlocal bar
        if bar is None:
            bar = episode_bar(desc, total, 0, True)
        bar.update(1)
        if done == total:
            bar.close()

    return update


def stage2_step(cfg, init: Path, ckpt: Path, log) -> bool:
    """`train stage2` of `init` into `ckpt` with cfg.stage2 (kept when it has stage2.iters, else resumed or started);
    whether it was kept."""
    from navcmpo.eval.validation import make_validator
    from navcmpo.train.stage2 import train_stage2

    resume = _resume(ckpt, cfg.stage2.iters)
    if resume is None:
        _say(log, f"[train stage2] {ckpt} has {cfg.stage2.iters} iterations, kept")
        return True
    _say(log, f"[train stage2] {init} on {cfg.stage2.robot} -> {ckpt}{' (resuming)' if resume else ''}")
    train_stage2(cfg, init, ckpt, resume=resume, overwrite=not resume, validator=make_validator)
    return False


def adapt_eval_config(cfg):
    """cfg with eval on cfg.stage2.robot, quickstart.adapt_episodes per family (None: eval.episodes)."""
    return cfg.model_copy(update={"eval": cfg.eval.model_copy(update={
        "robot": cfg.stage2.robot, "episodes": cfg.quickstart.adapt_episodes or cfg.eval.episodes})})


def stage2_policy(ckpt: Path) -> str:
    """What to evaluate of a Stage 2 run: its best-validating checkpoint (stage2.val_every), else its last."""
    from navcmpo.train.stage2 import BEST

    best = ckpt / BEST
    return str(best if best.is_dir() else ckpt)


def _adapt(cfg, navcmp: Path, out: Path, log, progress) -> list[tuple[str, dict]]:
    """Stage 1 navcmp on cfg.stage2.robot, its Stage 2 fine-tune there, and that checkpoint on the same episodes."""
    robot = cfg.stage2.robot
    ecfg = adapt_eval_config(cfg)
    before = evaluate_step(ecfg, str(navcmp), f"navcmp-{robot}", out, log, progress)
    ckpt = out / f"ckpt_navcmpo_{robot}"
    stage2_step(cfg, navcmp, ckpt, log)
    after = evaluate_step(ecfg, stage2_policy(ckpt), f"navcmpo-{robot}", out, log, progress)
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


def split_scene_files(cfg) -> tuple[list[str], list[str]]:
    """(training files, held-out files) of cfg.scene_files.paths, expanded: the last quickstart.held_out_files
    are held out (None: a quarter, at least one, of two or more files; none of one)."""
    from navcmpo.errors import NavcmpoError
    from navcmpo.sim.mesh_scenes import expand_paths

    files = [str(p) for p in expand_paths(cfg.scene_files.paths)]
    n = cfg.quickstart.held_out_files
    if n is None:
        n = max(1, len(files) // 4) if len(files) >= 2 else 0
    if n >= len(files):
        raise NavcmpoError(f"quickstart.held_out_files {n} leaves none of the {len(files)} scene files to train on; "
                           "hold out fewer or give more files")
    return files[:len(files) - n], files[len(files) - n:]


def _with_files(cfg, files: list[str], **eval_update):
    """`cfg` with scene_files.paths = `files` (and eval settings `eval_update`)."""
    return cfg.model_copy(update={"scene_files": cfg.scene_files.model_copy(update={"paths": list(files)}),
                                  "eval": cfg.eval.model_copy(update=eval_update)})


def _scene_chain_config(cfg, train: list[str]):
    """The build and rounds' config of the scene chain: the training files; rounds drive in them only,
    unless aggregate.families or aggregate.file_share says otherwise (a share: in every scene of the store)."""
    from navcmpo.config import CUSTOM

    cfg = _with_files(cfg, train)
    if cfg.aggregate.families is None and cfg.aggregate.file_share is None:
        cfg = cfg.model_copy(update={"aggregate": cfg.aggregate.model_copy(update={"families": [CUSTOM]})})
    return cfg


def _check_init(init: Path, methods: tuple[str, ...]) -> None:
    from navcmpo.errors import NavcmpoError
    from navcmpo.models.checkpoint import read_checkpoint_meta

    method = read_checkpoint_meta(init)["config"]["generator"]["method"]
    if methods != (method,):
        raise NavcmpoError(f"--init {init} is a {method} checkpoint; it fine-tunes that method only: "
                           f"pass --methods {method}")


def _scene_evals(cfg, report: QuickstartReport, trained: list[tuple[str, str]], train: list[str], held: list[str],
                 out: Path, log, progress) -> None:
    """Held-out routes of the training files, the held-out files, and the benchmark (see the module doc)."""
    sets = [("routes", train)] + ([("buildings", held)] if held else [])
    for suffix, files in sets:
        ecfg = _with_files(cfg, files, families=[], episodes=cfg.quickstart.route_episodes)
        for policy, name in [*trained, ("expert", "expert"), ("straight", "straight")]:
            report.names.append(f"{name}-{suffix}")
            report.summaries.append(evaluate_step(ecfg, policy, f"{name}-{suffix}", out, log, progress))
    bench = _with_files(cfg, [])
    for policy, name in trained:
        report.names.append(name)
        # the init's benchmark evaluation is the same for every building: the run that made it may have it
        reuse = (Path(policy).parent,) if name == "init" else ()
        report.summaries.append(evaluate_step(bench, policy, name, out, log, progress, reuse=reuse))


def run_quickstart(cfg, out: str | Path, *, methods: tuple[str, ...] = ("navcmp",), init: str | Path | None = None,
                   log: Callable[[str], None] | None = None, progress=None) -> QuickstartReport:
    """Run (or resume) the chain on `cfg`; returns the eval summaries and the profile, written to results.json.

    `init`: a checkpoint whose weights round 0 fine-tunes (one method, the checkpoint's)."""
    from navcmpo.artifacts import write_json
    from navcmpo.eval.benchmark import GIVEN_TASKS

    t0 = time.perf_counter()
    log = elapsed_log(log, t0)
    init = Path(init) if init is not None else None
    if init is not None:
        _check_init(init, methods)
    train, held = split_scene_files(cfg) if cfg.scene_files.paths else ([], [])
    chain = _scene_chain_config(cfg, train) if train else cfg
    base = None
    if train and init is not None and chain.data.families and cfg.quickstart.replay_init:
        base = init_store(init)  # the procedural part: the init's own data, not fresh expert episodes
        chain = chain.model_copy(update={"data": chain.data.model_copy(update={"families": []})})
    out = Path(out)
    if train:  # every file, held-out ones too, is checked before the chain starts (one-line errors)
        from navcmpo.sim.mesh_scenes import cache_root, prepare_scene_files
        from navcmpo.sim.robots import get_robot

        prepare_scene_files(_with_files(cfg, train + held), cache_root(out / "episodes.zarr"),
                            get_robot(cfg.data.robot))
    out.mkdir(parents=True, exist_ok=True)
    episodes = out / "episodes.zarr"
    build_and_label(chain, episodes, log, base)
    checkpoints = []
    for method in methods:
        mcfg = chain.model_copy(update={"generator": chain.generator.model_copy(update={"method": method})})
        last = train_rounds(mcfg, episodes, out, log, init)
        if init is not None and cfg.quickstart.init_share > 0:
            last = blend_step(last, init, out / f"ckpt_{method}_blend", cfg.quickstart.init_share, log)
        checkpoints.append(str(last))
    report = QuickstartReport(out)
    if train:
        trained = [*zip(checkpoints, methods), *([(str(init), "init")] if init is not None else [])]
        _scene_evals(cfg, report, trained, train, held, out, log, progress)
    else:
        for policy, name in [*zip(checkpoints, methods), ("expert", "expert"), ("straight", "straight")]:
            report.summaries.append(evaluate_step(cfg, policy, name, out, log, progress))
            report.names.append(name)
        if "none" in cfg.model.goal_kinds:  # no-goal exploration on the same episodes' starts
            ncfg = cfg.model_copy(update={"eval": cfg.eval.model_copy(update={"task": "nogoal"})})
            for policy, name in [*zip(checkpoints, methods), ("straight", "straight"), ("random-turn", "random-turn")]:
                report.summaries.append(evaluate_step(ncfg, policy, f"{name}-nogoal", out, log, progress))
                report.names.append(f"{name}-nogoal")
        for task, kind in GIVEN_TASKS.items():  # the same episodes, each goal given as the view from it, or its pixel
            if kind not in cfg.model.goal_kinds:
                continue
            tcfg = cfg.model_copy(update={"eval": cfg.eval.model_copy(update={"task": task})})
            for policy, name in [*zip(checkpoints, methods), ("random-turn", "random-turn")]:
                report.summaries.append(evaluate_step(tcfg, policy, f"{name}-{task}", out, log, progress))
                report.names.append(f"{name}-{task}")
        if cfg.quickstart.stage2 and "navcmp" in methods:
            for name, summary in _adapt(cfg, Path(checkpoints[methods.index("navcmp")]), out, log, progress):
                report.names.append(name)
                report.summaries.append(summary)
        report.profile = _profile(cfg, checkpoints, out, log)
    doc = {"schema": RESULTS_KIND, "schema_version": 1, "preset": cfg.preset,
           "minutes": (time.perf_counter() - t0) / 60.0,  # this run's wall time (a resumed run counts its part)
           "summaries": dict(zip(report.names, report.summaries)), "profile": report.profile}
    if train:
        doc["scene_files"] = {"train": train, "held_out": held, "init": str(init) if init is not None else None}
    write_json(out / "results.json", doc, overwrite=True)
    from navcmpo.eval.report import write_report

    _say(log, f"[report] -> {write_report(out)}")
    return report
