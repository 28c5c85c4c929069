"""Benchmark episode sets, deterministic from (family, seed).

A family's set has `episodes` start/goal pairs spread round-robin over
`scenes_per_family` scenes. Scene seeds and the per-episode sampling RNG come
from `numpy.random.SeedSequence` keyed by a benchmark tag, the family and the
seed, so the set is the same on every machine, in every worker layout, and
its scenes are disjoint from the training scenes of `data build` (which use
small consecutive seeds). The geodesic distance range per family (longer in
the cluttered families than indoors, as NavDP) is the simulator's
(`navcmpo.sim.episodes.sample_start_goal`).

Scenes from files (family `custom`) get `episodes` episodes each, sampled in the
file's largest free region with the range of its options; their specs carry the
scene's JSON, so a worker runs them without preparing the file again.
"""

from __future__ import annotations

import json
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
    scene_spec: str = ""  # the SceneSpec JSON of a scene from a file; "" for generated scenes

    @property
    def scene_name(self) -> str:
        """The file of a file scene, "" for a generated one."""
        return json.loads(self.scene_spec)["source"]["file"] if self.scene_spec else ""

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
            out[k] = _spec(start_index + k, family, scene, k, start, goal, geo, ep_seed)
    return out  # type: ignore[return-value]


def _spec(index, family, scene, k, start, goal, geo, ep_seed, scene_spec: str = "") -> EpisodeSpec:
    return EpisodeSpec(index, family, int(scene), k, tuple(float(v) for v in np.asarray(start)[:3]),
                       tuple(float(v) for v in np.asarray(goal)[:2]), float(geo), ep_seed, scene_spec)


def file_episodes(files: list, seed: int, episodes: int, radius: float, start_index: int = 0,
                  grid_resolution: float = 0.05, cap: float | None = None) -> list[EpisodeSpec]:
    """`episodes` episodes in each prepared file scene (SceneSpecs of family custom), files in order."""
    from navcmpo.sim.episodes import sample_start_goal, scene_distance_range
    from navcmpo.sim.mesh_scenes import scene_geometry
    from navcmpo.sim.scenes import CUSTOM, FAMILY_CODES

    if episodes < 1:
        raise NavcmpoError(f"--episodes {episodes}: need at least 1 episode per scene file")
    out = []
    for spec in files:
        geometry = scene_geometry(spec, resolution=grid_resolution)
        dist_range, text = scene_distance_range(spec, cap), spec.to_json()
        for k in range(episodes):
            # keyed by the file's content (spec.seed), so a file keeps its episodes wherever it is listed
            ep_seed = int(np.random.SeedSequence([_TAG, FAMILY_CODES[CUSTOM], int(seed), spec.seed, k])
                          .generate_state(1)[0]) & 0x7FFF_FFFF
            start, goal, geo = sample_start_goal(geometry, CUSTOM, np.random.default_rng(ep_seed), radius, dist_range)
            out.append(_spec(start_index + len(out), CUSTOM, spec.seed, len(out), start, goal, geo, ep_seed, text))
    return out


def benchmark_episodes(cfg, families: list[str], seed: int, episodes: int, robot: str,
                       files: list = ()) -> list[EpisodeSpec]:
    """All families' sets, then those of the prepared file scenes `files`, indexed 0..E-1 in that order."""
    from navcmpo.sim.robots import get_robot

    body = get_robot(robot)
    # The same cap as NavEnv's own sampling: half the time limit at full speed.
    cap = 0.5 * body.v_max * cfg.sim.max_episode_s
    specs: list[EpisodeSpec] = []
    for family in check_families(families) if families else []:
        specs += family_episodes(family, seed, episodes, cfg.eval.scenes_per_family, body.radius, len(specs),
                                 cfg.sim.grid_resolution, cap)
    if files:
        specs += file_episodes(list(files), seed, episodes, body.radius, len(specs), cfg.sim.grid_resolution, cap)
    return specs
