"""Open-loop diagnostics of a policy on the frames of a labelled (held-out) episodes store.

    open_loop(policy, store, frames=256, candidates=16, seed=0) -> dict

For each sampled frame (its episode goal, no later-frame goals) the policy
plans K candidates as it does in closed loop, and each is compared with what
the simulator's geometry says:
- waypoint error: mean XY distance to the expert label over the first
  `near` waypoints (what the tracker executes before the next plan), for the
  chosen candidate and for the best of the K (what a perfect ranker could pick);
  split by the frame's obstacle distance (min OPP label) and by the expert's
  turn (heading of waypoint 4);
- ranking: the true critic score of every candidate (train.critic_targets.TrueScorer,
  the labels' score on the scene's point cloud), the Spearman correlation of the critic's scores with the
  true ones per frame, and the true unsafe fraction of the chosen candidate
  against the candidates' mean;
- CGTR: how far the refinement moves the waypoints (metres, max over waypoints).
Shapes: F frames, K candidates, W waypoints.
"""

from __future__ import annotations

import numpy as np
import torch

from navcmpo.models.policy import INPUT_KEYS

OBSTACLE_BINS = ((0.0, 0.5), (0.5, 1.0), (1.0, np.inf))  # metres to the nearest obstacle
TURN_BINS = ((0.0, 15.0), (15.0, 45.0), (45.0, 180.0))  # degrees, heading of expert waypoint 4


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def _binned(values: np.ndarray, key: np.ndarray, bins) -> dict:
    out = {}
    for lo, hi in bins:
        m = (key >= lo) & (key < hi)
        out[f"{lo:g}-{hi:g}"] = {"frames": int(m.sum()),
                                 "median": float(np.median(values[m])) if m.any() else None}
    return out


def _frames(dataset, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(len(dataset), size=min(n, len(dataset)), replace=False))


def _cgtr_moves(policy, obs: dict, K: int, seed: int) -> np.ndarray:
    """(F*K,) metres the CGTR step moves each candidate's farthest waypoint."""
    moves = []
    pc = policy.cfg.plan

    def record(z):
        out = policy.cgtr(z, mem, pc.eta, pc.delta)
        moves.append((policy.denormalize(out) - policy.denormalize(z))[..., :2].norm(dim=-1).amax(-1))
        return out

    with torch.no_grad():
        cond = policy.encode_obs(obs).repeat(K)
        mem = policy.critic_memory(cond)
        gen = torch.Generator().manual_seed(seed)
        policy.generator.sample(cond, policy.cfg.generator.sample_steps, guide=record, generator=gen)
    return moves[0].numpy()


def open_loop(policy, store, frames: int = 256, candidates: int = 16, near: int = 6, seed: int = 0,
              batch: int = 16, cgtr: bool | None = None) -> dict:
    """The diagnostics above for `policy` (a NavPolicy) on `frames` frames of the labelled `store`;
    `cgtr` None = the policy's default."""
    from navcmpo.data.dataset import NavDataset
    from navcmpo.train.critic_targets import TrueScorer

    policy.eval()
    # every frame with its episode goal (a no-goal, image- or pixel-goal policy's loader would replace a share)
    shares = dict.fromkeys(("nogoal_share", "image_share", "pixel_share"), 0.0)
    cfg = policy.cfg.model_copy(update={"stage1": policy.cfg.stage1.model_copy(update=shares)})
    ds = NavDataset(store, cfg, later_goal_prob=0.0)
    scorer = TrueScorer(store, ds.labels_attrs)
    picked = _frames(ds, frames, seed)
    rows = {k: [] for k in ("err_chosen", "err_best", "opp_min", "turn", "rho", "unsafe_chosen", "unsafe_mean",
                            "true_chosen", "true_best", "cgtr_move")}
    for lo in range(0, len(picked), batch):
        items = ds.__getitems__(picked[lo:lo + batch].tolist())
        obs = {k: torch.stack([it[k] for it in items]).numpy() for k in INPUT_KEYS if k in items[0]}
        res = policy.plan(obs, candidates=candidates, seed=seed + lo, cgtr=cgtr)
        label = np.stack([it["traj"].numpy() for it in items])
        err = np.linalg.norm(res.candidates[..., :near, :2] - label[:, None, :near, :2], axis=-1).mean(-1)  # (F,K)
        chosen, rows_f = res.index, np.arange(len(items))  # the executed choice (the guard may pass over the best)
        rows["err_chosen"] += err[rows_f, chosen].tolist()
        rows["err_best"] += err.min(1).tolist()
        rows["opp_min"] += [float(it["opp"].min()) for it in items]
        rows["turn"] += np.degrees(np.abs(np.arctan2(label[:, 3, 1], label[:, 3, 0]))).tolist()
        pose, scene, goal = (np.stack([it[k].numpy() for it in items]) for k in ("pose", "scene", "goal_world"))
        unsafe = scorer.unsafe(res.candidates, pose, scene)  # (F,K)
        true = scorer.scores(res.candidates, pose, goal, unsafe)
        rows["rho"] += [_spearman(res.scores[b], true[b]) for b in rows_f]
        rows["unsafe_chosen"] += unsafe[rows_f, chosen].tolist()
        rows["unsafe_mean"] += unsafe.mean(1).tolist()
        rows["true_chosen"] += true[rows_f, chosen].tolist()
        rows["true_best"] += true.max(1).tolist()
        rows["cgtr_move"] += _cgtr_moves(policy, obs, candidates, seed + lo).tolist()
    r = {k: np.asarray(v, dtype=float) for k, v in rows.items()}
    return {
        "frames": int(len(picked)), "candidates": int(candidates), "near_waypoints": int(near), "cgtr": cgtr,
        "waypoint_error_m": {"chosen_median": float(np.median(r["err_chosen"])),
                             "best_of_k_median": float(np.median(r["err_best"])),
                             "chosen_by_obstacle_m": _binned(r["err_chosen"], r["opp_min"], OBSTACLE_BINS),
                             "chosen_by_turn_deg": _binned(r["err_chosen"], r["turn"], TURN_BINS)},
        "ranking": {"spearman_mean": float(np.nanmean(r["rho"])) if np.isfinite(r["rho"]).any() else None,
                    "unsafe_chosen_mean": float(r["unsafe_chosen"].mean()),
                    "unsafe_candidates_mean": float(r["unsafe_mean"].mean()),
                    "true_score_chosen_mean": float(r["true_chosen"].mean()),
                    "true_score_best_mean": float(r["true_best"].mean())},
        "cgtr_move_m": {"median": float(np.median(r["cgtr_move"])), "p90": float(np.percentile(r["cgtr_move"], 90))},
    }
