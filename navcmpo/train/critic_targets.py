"""True critic scores of trajectories the generator samples during training.

The labelled trajectories (the expert's and its augmentations) are not what the
critic ranks at inference: it ranks the generator's candidates, refined by
CGTR, and its rank correlation with the true score over those candidates is
low, lowest after CGTR (benchmarks/bench_learning.py measures it). So Stage 1
can also score fresh samples (and CGTR-refined ones) of every batch with the
simulator's geometry, by the same function as the labels
(`navcmpo.data.labels.critic_from_unsafe`), and train the critic on them
(stage1.critic_samples).

Shapes: B batch, S samples per item, W waypoints.
"""

from __future__ import annotations

import numpy as np

from navcmpo.data.labels import (critic_from_unsafe, obstacle_tree, odometry_trail, to_world, trail_distance,
                                 unsafe_fraction)


class TrueScorer:
    """Scores robot-frame trajectories of training items on their scene's obstacle points."""

    def __init__(self, store, labels_attrs: dict, nogoal_explore: float = 0.0):
        self.store = str(store)
        self.d_safe = float(labels_attrs["d_safe"])
        self.lambda_c, self.lambda_g = float(labels_attrs["lambda_c"]), float(labels_attrs["lambda_g"])
        self.lambda_e = float(nogoal_explore)  # as the loader labels no-goal items (stage1.nogoal_explore)
        self._trees: dict[int, object] = {}
        self._root = None

    def _tree(self, scene: int):
        if scene not in self._trees:
            import zarr

            if self._root is None:
                self._root = zarr.open_group(self.store, mode="r")
            self._trees[scene] = obstacle_tree(self._root[f"scenes/{scene}/points"][:])
        return self._trees[scene]

    def unsafe(self, traj: np.ndarray, pose: np.ndarray, scene: np.ndarray) -> np.ndarray:
        """traj (B, S, W, 3) robot frame, pose (B, 3) world, scene (B,) -> fraction of unsafe waypoints (B, S)."""
        world = to_world(traj, pose)
        out = np.empty(traj.shape[:2])
        for k in np.unique(scene):
            m = scene == k
            out[m] = unsafe_fraction(world[m], self._tree(int(k)), self.d_safe)
        return out

    def __call__(self, traj: np.ndarray, pose: np.ndarray, scene: np.ndarray, goal_world: np.ndarray,
                 odom: np.ndarray | None = None) -> np.ndarray:
        """traj (B, S, W, 3) robot frame, pose (B, 3) world, scene (B,), goal_world (B, 2) -> scores (B, S);
        `odom` (B, P, 3) the items' odometry windows (robot frame; None: no odometry), which no-goal items'
        progress term measures from."""
        return self.scores(traj, pose, goal_world, self.unsafe(traj, pose, scene), odom)

    def scores(self, traj: np.ndarray, pose: np.ndarray, goal_world: np.ndarray, unsafe: np.ndarray,
               odom: np.ndarray | None = None) -> np.ndarray:
        """The critic score of trajectories whose unsafe fractions (B, S) are known (labels.critic_from_unsafe)."""
        explore = trail_distance(traj, odometry_trail(odom, len(traj))) if self.lambda_e else None
        return critic_from_unsafe(unsafe, to_world(traj, pose), goal_world[:, None], self.lambda_c, self.lambda_g,
                                  explore, self.lambda_e)
