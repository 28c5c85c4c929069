"""Latency of one planning step, broken down into encode / generate / CGTR / rank.

Each policy plans on the same synthetic observation (latency does not depend
on the pixel values or the weights): `warmup` untimed calls, then `repeats`
timed rounds in which the policies take turns. The wall time of a call is
measured around `policy.plan(..., profile=True)` (with a CUDA synchronise on a
GPU); the breakdown is the median over repeats of `PlanResult.timings_ms`.

Shapes: B observations per call (ProfileConfig.batch), N RGB frames, H x W images.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from navcmpo.artifacts import stamp, write_h5, write_json
from navcmpo.errors import NavcmpoError

PROFILE_KIND = "navcmpo.profile"
BREAKDOWN_KEYS = ("encode", "generate", "cgtr", "rank")


@dataclass
class ProfileEntry:
    """One policy to time: `plan` holds the keyword overrides (steps, candidates, cgtr)."""

    name: str
    policy: object
    cfg: object  # NavcmpoConfig the policy was built with
    plan: dict = field(default_factory=dict)
    label: str | None = None  # the method it reports (a Stage 2 checkpoint: navcmpo); None = the generator's

    @property
    def method(self) -> str:
        return self.label or self.cfg.generator.method

    def resolved(self) -> dict:
        """steps, candidates, cgtr as they will run (None in `plan` = the policy's config)."""
        from navcmpo.methods import resolve_plan

        res = resolve_plan(self.cfg, **self.plan)
        return {"steps": res["steps"], "candidates": res["candidates"], "cgtr": res["cgtr"]}


# Per-step delta statistics for a random-weight model (latency does not depend on them).
RANDOM_STATS = {"delta_mean": [0.1, 0.0, 0.0], "delta_std": [0.02, 0.02, 0.05]}


def checkpoint_entry(cfg, path: str, plan: dict, name: str | None = None) -> ProfileEntry:
    """The checkpoint `path` (loaded) planned with `plan`, reported as `name` (default: the path)."""
    from navcmpo.eval.policy_spec import load_agent

    agent, ckpt_cfg = load_agent(path, cfg, plan)
    default = path + (f" [{cfg.eval.runtime}]" if cfg.eval.runtime != "torch" else "")
    return ProfileEntry(name or default, agent.policy, ckpt_cfg, dict(plan), agent.method)


def build_entries(cfg, checkpoints: list[str], methods: list[str], plan: dict) -> list[ProfileEntry]:
    """Checkpoints (loaded) then random-weight models of `methods` built on cfg's preset."""
    from navcmpo.config import METHODS

    for method in methods:  # check all names before building anything
        if method not in METHODS:
            raise NavcmpoError(f"unknown method {method!r}; valid: {', '.join(METHODS)}")
    entries = [checkpoint_entry(cfg, path, plan) for path in checkpoints]
    if methods:
        from navcmpo.models.policy import build_policy
    for method in methods:
        from navcmpo.methods import resolve_plan

        mcfg = cfg.model_copy(update={"generator": cfg.generator.model_copy(update={"method": method})})
        resolve_plan(mcfg, **plan)  # out-of-range settings refused before a model is built
        entries.append(ProfileEntry(method, build_policy(mcfg, RANDOM_STATS), mcfg, dict(plan)))
    return entries


def timing_stats(samples_ms) -> dict:
    """{median_ms, p10_ms, p90_ms} of a list of timings."""
    a = np.asarray(samples_ms, dtype=np.float64)
    if a.size == 0:
        raise ValueError("no timing samples")
    p10, med, p90 = np.percentile(a, [10, 50, 90])
    return {"median_ms": float(med), "p10_ms": float(p10), "p90_ms": float(p90)}


def synthetic_observation(cfg, batch: int = 1, seed: int = 0) -> dict:
    """obs dict: rgb (B,N,H,W,3) uint8, depth (B,H,W) float32 in [0.1, 5], goal (B,2) float32 4 m ahead,
    with sim.odometry odom (B,P,3), with sim.memory grid (B,2,G,G)."""
    rng = np.random.default_rng(seed)
    s = cfg.sim
    rgb = rng.integers(0, 256, (batch, s.rgb_history, s.image_height, s.image_width, 3), dtype=np.uint8)
    depth = rng.uniform(s.depth_min, s.depth_max, (batch, s.image_height, s.image_width)).astype(np.float32)
    goal = np.tile(np.array([[4.0, 0.5]], dtype=np.float32), (batch, 1))
    obs = {"rgb": rgb, "depth": depth, "goal": goal}
    if s.odometry:  # the robot drove straight at 0.5 m/s
        past = np.arange(-s.odometry, 0, dtype=np.float32) * 0.5 * s.plan_interval_s
        obs["odom"] = np.tile(np.stack([past, 0 * past, 0 * past], -1)[None], (batch, 1, 1))
    if s.memory:  # a tenth of the cells occupied, a third seen floor
        cells = (batch, s.memory_cells, s.memory_cells)
        obs["grid"] = np.stack([rng.random(cells) < 0.1, rng.random(cells) < 0.3], 1).astype(np.float32)
    return obs


def check_device(device: str) -> str:
    """'cpu' or 'cuda[:i]' when available; otherwise a one-line error."""
    import torch

    if device == "cpu":
        return device
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise NavcmpoError(f"--device {device}: no CUDA GPU is available here (torch {torch.__version__}); use --device cpu")
        return device
    raise NavcmpoError(f"unknown device {device!r}; use cpu or cuda")


def _timed_plan(entry: ProfileEntry, obs: dict, device: str) -> tuple[float, dict]:
    """(wall ms, timings_ms) of one planning step."""
    from navcmpo.models.generators import cuda_sync

    kwargs = {k: v for k, v in entry.plan.items() if v is not None}
    cuda_sync(device)
    t0 = time.perf_counter()
    result = entry.policy.plan(obs, profile=True, **kwargs)
    cuda_sync(device)
    return 1e3 * (time.perf_counter() - t0), result.timings_ms or {}


def time_policies(entries: list[ProfileEntry], obs: list[dict], repeats: int, warmup: int, device: str) -> list[dict]:
    """Warm-up, then `repeats` rounds that time every entry once, in turn.

    Interleaving the policies spreads any change of machine load over all of
    them, so the ratios hold even on a shared machine. Returns per entry
    {"samples_ms" (R,), "timings" {key: (R,)}, "generate_steps" (R,T)}.
    """
    import torch

    raws = [{"samples_ms": [], "timings": {k: [] for k in BREAKDOWN_KEYS}, "generate_steps": []} for _ in entries]
    with torch.no_grad():
        for entry, o in zip(entries, obs):
            for _ in range(warmup):
                _timed_plan(entry, o, device)
        for _ in range(repeats):
            for entry, o, raw in zip(entries, obs, raws):
                wall, timings = _timed_plan(entry, o, device)
                raw["samples_ms"].append(wall)
                for key in BREAKDOWN_KEYS:
                    raw["timings"][key].append(float(timings.get(key, 0.0)))
                raw["generate_steps"].append([float(t) for t in timings.get("generate_steps", [])])
    return raws


def summarize_entry(entry: ProfileEntry, timed: dict) -> dict:
    """One `policies` item of the profile document (ratio_to_first filled by the caller)."""
    res = entry.resolved()
    breakdown = {k: float(np.median(v)) for k, v in timed["timings"].items()}
    # generate excludes CGTR (PlanResult.timings_ms); the raw per-step times are kept in the HDF5 file
    breakdown["generate_per_step"] = breakdown["generate"] / max(res["steps"], 1)
    return {"name": entry.name, "method": entry.method, **res, **timing_stats(timed["samples_ms"]),
            "breakdown_ms": breakdown, "ratio_to_first": None}


def profile_policies(entries: list[ProfileEntry], *, repeats: int, warmup: int, device: str = "cpu",
                     batch: int = 1) -> tuple[dict, list[dict]]:
    """Time every entry on a synthetic observation of its own shapes; returns (document, raw timings per entry)."""
    import torch

    if not entries:
        raise NavcmpoError("nothing to profile; pass --policy CKPT_DIR or --method M")
    for entry in entries:
        entry.policy.to(device).eval()
    raws = time_policies(entries, [synthetic_observation(e.cfg, batch) for e in entries], repeats, warmup, device)
    items = [summarize_entry(entry, raw) for entry, raw in zip(entries, raws)]
    first = items[0]["median_ms"]
    for item in items:
        item["ratio_to_first"] = float(item["median_ms"] / first) if first > 0 else None
    device_name = torch.cuda.get_device_name(device) if device.startswith("cuda") else "cpu"
    doc = {**stamp(PROFILE_KIND), "device": device, "device_name": device_name,
           "threads": int(torch.get_num_threads()), "repeats": int(repeats), "warmup": int(warmup),
           "batch": int(batch), "policies": items}
    return doc, raws


def write_profile(out: str | Path, doc: dict, raws: list[dict], config: dict, *, json_path=None, overwrite: bool = False) -> Path:
    """HDF5: policies/<i>/{latency_ms (R,), encode, generate, cgtr, rank (R,), generate_steps (R,T)} + attrs."""
    import json

    attrs = {"device": doc["device"], "device_name": doc["device_name"], "threads": doc["threads"],
             "repeats": doc["repeats"], "warmup": doc["warmup"], "batch": doc["batch"]}
    with write_h5(out, PROFILE_KIND, config, overwrite=overwrite, attrs=attrs) as f:
        for i, (item, raw) in enumerate(zip(doc["policies"], raws)):
            g = f.create_group(f"policies/{i}")
            g.attrs["summary"] = json.dumps(item)
            g.create_dataset("latency_ms", data=np.asarray(raw["samples_ms"], dtype=np.float64))
            for key, values in raw["timings"].items():
                g.create_dataset(key, data=np.asarray(values, dtype=np.float64))
            steps = [s for s in raw["generate_steps"] if s]
            if steps and len({len(s) for s in steps}) == 1:
                g.create_dataset("generate_steps", data=np.asarray(steps, dtype=np.float64))
    if json_path is not None:
        write_json(json_path, doc, overwrite=overwrite)
    return Path(out)


def run_profile(cfg, policies: list[str], methods: list[str], plan: dict | None = None, out: str | Path = "profile.h5",
                json_path: str | Path | None = None, *, overwrite: bool = False) -> dict:
    """Time checkpoints `policies` then random-weight models of `methods` (on cfg's preset) with cfg.profile's
    repeats, warm-up, device, threads and batch; write the HDF5 and the JSON (default: `out` with .json).
    Returns the profile document."""
    if not policies and not methods:
        raise NavcmpoError("nothing to profile; pass --policy CKPT_DIR or --method M (repeatable)")
    plan = {k: v for k, v in (plan or {}).items() if v is not None}
    return profile_to_files(cfg, lambda: build_entries(cfg, policies, methods, plan), out, json_path,
                            overwrite=overwrite)


def profile_to_files(cfg, build, out: str | Path = "profile.h5", json_path: str | Path | None = None, *,
                     overwrite: bool = False) -> dict:
    """Time the entries `build()` returns (built after cfg.profile's threads are set) with cfg.profile's
    repeats, warm-up, device and batch; write the HDF5 and the JSON (default: `out` with .json)."""
    from navcmpo.eval.results import ensure_new

    out = Path(out)
    json_path = Path(json_path) if json_path is not None else out.with_suffix(".json")
    ensure_new([out, json_path], overwrite)
    pc = cfg.profile
    device = check_device(pc.device)
    if pc.threads:
        import torch

        torch.set_num_threads(pc.threads)
    entries = build()
    doc, raws = profile_policies(entries, repeats=pc.repeats, warmup=pc.warmup, device=device, batch=pc.batch)
    write_profile(out, doc, raws, cfg.to_dict(), json_path=json_path, overwrite=overwrite)
    return doc
