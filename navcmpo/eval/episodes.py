"""Benchmark episode sets, deterministic from (family, seed).

A family's set has `episodes` start/goal pairs spread round-robin over
`scenes_per_family` scenes. Scene seeds and the per-episode sampling RNG come
from `numpy.random.SeedSequence` keyed by a benchmark tag, the family and the
seed, so the set is the same on every machine, in every worker layout, and
its scenes are disjoint from the training scenes of `data build` (which use
small consecutive seeds). The geodesic distance range per family (longer in
the cluttered families than indoors, as NavDP) is the simulator's
(`navcmpo.sim.episodes.sample_start_goal`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from navcmpo.config import FAMILIES, check_families
from navcmpo.errors import NavcmpoError

_TAG = 0x6E61_7665  # "nave": keeps benchmark seeds apart from other uses of the same seed


@dataclass(frozen=True)
class EpisodeSpec:
    """One benchmark episode: start (3,) world pose, goal (2,) world xy, geodesic start-goal length."""

    index: int
    family: str
    scene: int
    episode: int  # index within its family
    start: tuple[float, float, float]
    goal: tuple[float, float]
    geodesic_length: float
    seed: int  # the episode's own seed (env reset, policy noise)

    def to_dict(self) -> dict:
        return asdict(self)


def _family_index(family: str) -> int:
    return FAMILIES.index(family)


def scene_seeds(family: str, seed: int, n: int) -> list[int]:
    """The n scene seeds of a family's benchmark set (31-bit ints)."""
    state = np.random.SeedSequence([_TAG, _family_index(family), int(seed)]).generate_state(n)
    return [int(s) & 0x7FFF_FFFF for s in state]


def episode_seed(family: str, seed: int, k: int) -> int:
    return int(np.random.SeedSequence([_TAG, _family_index(family), int(seed), 1, k]).generate_state(1)[0]) & 0x7FFF_FFFF


def family_episodes(family: str, seed: int, episodes: int, scenes: int, radius: float, start_index: int = 0,
                    grid_resolution: float = 0.05, cap: float | None = None) -> list[EpisodeSpec]:
    """The family's episode set; builds each scene's geometry once.

    cap: the longest geodesic a robot can drive in the time limit (the range shrinks to it).
    """
    from navcmpo.sim.episodes import distance_range, sample_start_goal
    from navcmpo.sim.geometry import SceneGeometry
    from navcmpo.sim.scenes import generate_scene

    if episodes < 1:
        raise NavcmpoError(f"--episodes {episodes}: need at least 1 episode per family")
    seeds = scene_seeds(family, seed, min(scenes, episodes))
    dist_range = distance_range(family, cap)
    out: list[EpisodeSpec | None] = [None] * episodes
    for j, scene in enumerate(seeds):
        geometry = SceneGeometry.from_spec(generate_scene(family, scene), resolution=grid_resolution)
        for k in range(j, episodes, len(seeds)):
            ep_seed = episode_seed(family, seed, k)
            start, goal, geo = sample_start_goal(geometry, family, np.random.default_rng(ep_seed), radius, dist_range)
            out[k] = EpisodeSpec(start_index + k, family, scene, k, tuple(float(v) for v in np.asarray(start)[:3]),
                                 tuple(float(v) for v in np.asarray(goal)[:2]), float(geo), ep_seed)
    return out  # type: ignore[return-value]


def benchmark_episodes(cfg, families: list[str], seed: int, episodes: int, robot: str) -> list[EpisodeSpec]:
    """All families' sets, indexed 0..E-1 in family order."""
    from navcmpo.sim.robots import get_robot

    body = get_robot(robot)
    # The same cap as NavEnv's own sampling: half the time limit at full speed.
    cap = 0.5 * body.v_max * cfg.sim.max_episode_s
    specs: list[EpisodeSpec] = []
    for family in check_families(families):
        specs += family_episodes(family, seed, episodes, cfg.eval.scenes_per_family, body.radius, len(specs),
                                 cfg.sim.grid_resolution, cap)
    return specs
