"""Stage 2's learning curve: closed-loop success on a fixed validation episode set, planned as eval plans.

    make_validator(cfg, robot, scenes) -> validate(checkpoint_dir) -> SR   what train_stage2 calls (validator=)
    validation_episodes(cfg, robot, scenes, n, seed) -> [EpisodeSpec]   start/goal pairs in the training scenes
    check_disjoint(cfg, scenes)                                          refuses scenes of the benchmark's sets

Training sits below evaluation (tests/test_imports.py), so Stage 2 does not import this: its callers
(the CLI, the quickstart, a Python user) hand `make_validator` to `train_stage2`.

The episodes are drawn in Stage 2's own training scenes (generated ones, by
NavEnv's sampler) from seeds of a validation tag, so no setting is ever chosen
on the benchmark's episodes (navcmpo.eval.episodes), and they are the same at
every validation of a run.
"""

from __future__ import annotations

import numpy as np

from navcmpo.errors import NavcmpoError

_TAG = 0x7661_6C32  # "val2"


def check_disjoint(cfg, scenes: list[dict]) -> None:
    """NavcmpoError where a generated validation scene is one of the benchmark's (cfg.eval's seed and scenes)."""
    from navcmpo.eval.episodes import scene_seeds

    ev = cfg.eval
    bench = {(f, s) for f in {c["scene"][0] for c in scenes if "scene" in c}
             for s in scene_seeds(f, ev.seed, ev.scenes_per_family)}
    clash = sorted({tuple(c["scene"]) for c in scenes if "scene" in c} & bench)
    if clash:
        raise NavcmpoError(f"the Stage 2 validation scenes include benchmark scenes ({clash[0][0]} seed {clash[0][1]}"
                           f"{' and more' if len(clash) > 1 else ''}); validate on training scenes: drop them from "
                           "the scene list or change eval.seed")


def validation_episodes(cfg, robot: str, scenes: list[dict], n: int, seed: int):
    """n episodes spread round-robin over the generated scenes of `scenes` (NavEnv reset options)."""
    from navcmpo.eval.episodes import _spec
    from navcmpo.sim.env import NavEnv

    generated = [c for c in scenes if "scene" in c]
    if not generated:
        raise NavcmpoError("stage2.val_every needs generated training scenes (stage2.families) to validate in")
    check_disjoint(cfg, generated)
    env = NavEnv(cfg, robot=robot, family=generated[0]["scene"][0], scene_seed=generated[0]["scene"][1])
    out = []
    try:
        for k in range(n):
            family, scene = generated[k % len(generated)]["scene"]
            ep_seed = int(np.random.SeedSequence([_TAG, int(seed), k]).generate_state(1)[0]) & 0x7FFF_FFFF
            _, info = env.reset(seed=ep_seed, options={"scene": (family, scene)})
            out.append(_spec(k, family, scene, k, info["pose"], info["goal"], info["geodesic_length"], ep_seed))
    finally:
        env.close()
    return out


def success_rate(records: list[dict]) -> float:
    return float(np.mean([r["termination"] == "success" for r in records])) if records else float("nan")


def make_validator(cfg, robot: str, scenes: list[dict]):
    """validate(checkpoint_dir) -> SR on cfg.stage2.val_episodes fixed episodes in `scenes`, run by
    cfg.stage2.val_workers processes; the episodes are drawn (and checked) here, once."""
    from navcmpo.cluster import check_backend
    from navcmpo.eval.benchmark import run_specs

    check_backend(cfg.cluster)  # validation runs where eval runs (cluster): fail before training, not at the first
    s2 = cfg.stage2
    specs = validation_episodes(cfg, robot, scenes, s2.val_episodes, s2.val_seed)

    def validate(checkpoint: str) -> float:
        return success_rate(run_specs(cfg, specs, str(checkpoint), {}, robot, s2.val_workers))

    return validate
