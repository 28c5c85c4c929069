"""Scenes for a trainer to draw from: generated families and scene files alike (the Stage 2 entry point).

    from navcmpo.sim.mesh_scenes import cache_root
    from navcmpo.sim.robots import get_robot
    from navcmpo.sim.scene_source import SceneSource

    source = SceneSource.from_config(cfg, cache_root(out), get_robot(cfg.data.robot))  # prepares the files once
    spec = source.draw(rng)                                    # a SceneSpec, picklable (vector env workers)
    obs, info = env.reset(seed=s, options={"spec": spec})      # NavEnv keeps an identical spec loaded

Each draw picks one entry uniformly among the families and the files; a family entry is a freshly
generated scene (a 31-bit seed from `rng`), a file entry its prepared scene. `parents` names the
files (with their content hashes) for the lineage of whatever the trainer writes.
"""

from __future__ import annotations

import numpy as np

from navcmpo.errors import NavcmpoError
from navcmpo.config import check_families
from navcmpo.sim.scenes import SceneSpec, generate_scene


class SceneSource:
    def __init__(self, families: list[str], files: list[SceneSpec]):
        for family in families:
            check_families([family], allow_all=False)
        if not families and not files:
            raise NavcmpoError("no scenes to draw from: give scene families or scene files (--scene-file)")
        self.families, self.files = list(families), list(files)

    @classmethod
    def from_config(cls, cfg, cache_root, robot=None, families: list[str] | None = None) -> "SceneSource":
        """Families (default cfg.data.families) and the files of cfg.scene_files, prepared under
        `cache_root` and, with `robot` (an Embodiment), checked to have room for it."""
        from navcmpo.sim.mesh_scenes import prepare_scene_files

        files = prepare_scene_files(cfg, cache_root, robot)
        return cls(list(cfg.data.families if families is None else families), files)

    def __len__(self) -> int:
        return len(self.families) + len(self.files)

    def draw(self, rng: np.random.Generator) -> SceneSpec:
        k = int(rng.integers(len(self)))
        if k < len(self.families):
            return generate_scene(self.families[k], int(rng.integers(2**31)))
        return self.files[k - len(self.families)]

    @property
    def parents(self) -> list[dict]:
        from navcmpo.sim.mesh_scenes import scene_parents

        return scene_parents(self.files)
