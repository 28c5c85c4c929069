"""An evaluated episode run again from its results file, as the evaluation ran it, and recorded.

    replay_eval_episode(results, index, out, policy=None) -> {"record", "stored", "same"}

Its own module: it drives the benchmark runner (eval/benchmark.py), which itself records episodes with
eval/recording.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from navcmpo.errors import NavcmpoError
from navcmpo.eval.recording import refuse_existing, require_rerun
from navcmpo.methods import PLAN_SETTINGS


def recorded_plan(attrs: dict) -> dict:
    """The NavPolicy.plan settings a results file's episodes were planned with (its settings_* attributes; None
    where it records none: the checkpoint's own)."""
    settings = {k[len("settings_"):]: v for k, v in attrs.items() if k.startswith("settings_")}
    plan = {k: settings.get(k) for k in PLAN_SETTINGS}
    if "nogoal_guard_margin" not in settings:  # a file from before it: every plan had guard_margin
        plan["nogoal_guard_margin"] = plan["guard_margin"]
    return plan


def replay_eval_episode(results: str | Path, index: int, out: str | Path, *, policy: str | None = None,
                        overwrite: bool = False) -> dict:
    """Run episode `index` of an eval results file again as the evaluation ran it, recording it to `out`.

    The file gives the config, seed, planner settings and torch threads of the run, so on the machine that
    ran it the replay drives the same path; on another CPU float rounding may differ (README). `policy`
    replaces the checkpoint path the file names (moved since). Returns {"record" (the replay's),
    "stored" (the file's), "same": same termination and path}.
    """
    from navcmpo.config import config_from_dict
    from navcmpo.eval.benchmark import run_specs
    from navcmpo.eval.episodes import EpisodeSpec, episode_seed
    from navcmpo.eval.policy_spec import is_checkpoint_spec
    from navcmpo.eval.results import read_results
    from navcmpo.config import CUSTOM

    records, attrs = read_results(results)
    if not 0 <= index < len(records):
        raise NavcmpoError(f"--episode {index}: {results} holds episodes 0..{len(records) - 1}")
    stored = records[index]
    if stored["family"] == CUSTOM:
        raise NavcmpoError(f"episode {index} of {results} is in a scene file, which a replay cannot rebuild yet; "
                           "record it while evaluating (navcmpo eval --record N)")
    require_rerun()
    refuse_existing(out, overwrite)
    policy = policy or str(attrs["policy"])
    if is_checkpoint_spec(policy) and "://" not in policy and not Path(policy).is_dir():
        raise NavcmpoError(f"{results} was evaluated with {policy}, which is not here; pass --policy CHECKPOINT_DIR")
    cfg = config_from_dict(attrs["config"])
    plan = recorded_plan(attrs)
    k = sum(r["family"] == stored["family"] for r in records[:index])  # its index within its family's set
    spec = EpisodeSpec(index, stored["family"], int(stored["scene"]), k, tuple(np.asarray(stored["start"]).tolist()),
                       tuple(np.asarray(stored["goal"]).tolist()), float(stored["geodesic_length"]),
                       episode_seed(stored["family"], int(attrs["seed"]), k))
    with _torch_threads(attrs.get("settings_threads") if is_checkpoint_spec(policy) else None):
        (record,) = run_specs(cfg, [spec], policy, plan, str(attrs["robot"]), 1, record={index: str(out)})
    same = (record["termination"] == stored["termination"] and record["path"].shape == stored["path"].shape
            and bool(np.allclose(record["path"], stored["path"], atol=1e-6)))
    return {"record": record, "stored": stored, "same": same}


class _torch_threads:
    """torch's intra-op threads set to `n` inside the block (None: unchanged); the evaluation's count
    decides how sums are split, hence the float rounding a replay must repeat."""

    def __init__(self, n) -> None:
        self.n, self.before = n, None

    def __enter__(self):
        if self.n:
            import torch

            self.before = torch.get_num_threads()
            torch.set_num_threads(int(self.n))
        return self

    def __exit__(self, *exc) -> None:
        if self.before is not None:
            import torch

            torch.set_num_threads(self.before)
