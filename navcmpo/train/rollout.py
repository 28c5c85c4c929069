"""Rollout collection for Stage 2: preallocated (S, E, ...) buffers filled from a vector env.

The planner is called once per step on the whole batch of E environments, as
eval plans (ChainActor.act: K candidates, CGTR, the critic's ranking, the turn
hold). Episodes run on across iterations: a `Collector` keeps each env's
episode, its return so far and its turn hold between calls; the envs are reset once, at the start of a run, and
`state` / `restore` carry all of it (each env's episode as its seed and the
trajectories driven, navcmpo.train.envs.TrainEnv.snapshot) across a
checkpoint, so a resumed run continues every episode where it was and a
checkpoint boundary changes nothing. The rollout horizon is a bootstrap
point, not an episode end. Finished episodes reset in the same step (gymnasium SAME_STEP
autoreset), so obs[s + 1] is the first observation of a new episode where step
s ended one; the final observation of a truncated episode is kept for
bootstrapping. Each step's ranked candidates are labelled with their true
critic scores by the env (TrainEnv: this robot's d_safe, the scene's points).
Shapes: S steps per env, E envs, n+1 stored chain states, K candidates,
W waypoints, C channels of z.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from navcmpo.sim.env import REWARD_TERMS
from navcmpo.train.ppo import ReturnScaler

ENDINGS = ("success", "stuck", "timeout")


@dataclass
class Rollout:
    obs: dict  # rgb (S+1, E, N, H, W, 3) uint8, depth (S+1, E, H, W), goal (S+1, E, 2); [S] = after the last step
    states: np.ndarray  # (S, E, n+1, W, C) the executed candidate's stochastic chain steps
    guided: np.ndarray | None  # (S, E, W, C) the CGTR-corrected state entering the last step
    reward: np.ndarray  # (S, E) as the env gave it
    scaled: np.ndarray  # (S, E) divided by the running return std
    terminated: np.ndarray  # (S, E) bool
    truncated: np.ndarray  # (S, E) bool
    terms: dict  # REWARD_TERMS (S, E), unweighted
    candidates: np.ndarray  # (S, E, K, W, 3) the ranked candidates, robot frame
    predicted: np.ndarray  # (S, E, K) the critic's scores that ranked them
    true_score: np.ndarray  # (S, E, K) their true scores (the label function on the scene's points)
    chosen: np.ndarray  # (S, E) the executed candidate's index
    final_obs: dict = field(default_factory=dict)  # (s, e) -> observation where a truncated episode ended
    episodes: list = field(default_factory=list)  # finished episodes: {return, length, termination, collided}
    chain_start: int = 0
    chain_steps: int = 0

    @property
    def shape(self) -> tuple[int, int]:
        return self.reward.shape


def _env_info(infos: dict, e: int, done: bool) -> dict:
    """The step info of env e: the final info where its episode ended (the top level then holds the reset's)."""
    src = infos["final_info"] if done else infos
    return {"terms": {k: float(src["reward_terms"][k][e]) for k in REWARD_TERMS},
            "true_score": src["candidate_scores"][e], "collided": bool(src["collided"][e]),
            "termination": src["termination"][e]}


class Collector:
    """The E envs' running episodes; `collect` runs S more planning steps in each."""

    def __init__(self, envs, actor, scaler: ReturnScaler):
        self.envs, self.actor, self.scaler = envs, actor, scaler
        self.obs = None

    @property
    def started(self) -> bool:
        return self.obs is not None

    def reset(self, seeds: list[int]) -> None:
        """New episodes in every env from `seeds`; returns so far, the turn hold and the scaler's running
        returns start at zero."""
        self.obs, _ = self.envs.reset(seed=seeds)
        E = len(seeds)
        self.ep_return, self.ep_len, self.ep_hit = np.zeros(E), np.zeros(E, int), np.zeros(E, bool)
        self.turn = np.zeros(E, np.int8)
        self.scaler.reset()

    def state(self) -> tuple[dict, dict]:
        """(tensors, meta) of the running episodes: each env's snapshot, returns so far, lengths, contacts,
        turn hold (the scaler's own state is saved with it by the trainer)."""
        snaps = self.envs.call("snapshot")
        tensors = {f"env/{e}/actions": np.ascontiguousarray(s["actions"]) for e, s in enumerate(snaps)}
        meta = {"envs": [{"base": int(s["base"]), "episode": int(s["episode"])} for s in snaps],
                "ep_return": self.ep_return.tolist(), "ep_len": self.ep_len.tolist(),
                "ep_hit": self.ep_hit.tolist(), "turn": self.turn.tolist()}
        return tensors, meta

    def restore(self, tensors: dict, meta: dict) -> None:
        """The running episodes of `state`: every env replays its episode to the step it had reached."""
        snaps = [{**m, "actions": np.asarray(tensors[f"env/{e}/actions"])} for e, m in enumerate(meta["envs"])]
        if len(snaps) != len(self.envs.call("snapshot")):
            raise ValueError(f"the saved rollout has {len(snaps)} envs, this run {len(self.envs.call('snapshot'))}")
        obs = self.envs.call("restore", snaps)
        self.obs = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
        self.ep_return = np.asarray(meta["ep_return"], np.float64)
        self.ep_len = np.asarray(meta["ep_len"], int)
        self.ep_hit = np.asarray(meta["ep_hit"], bool)
        self.turn = np.asarray(meta["turn"], np.int8)

    def collect(self, n_steps: int, generator=None) -> Rollout:
        from navcmpo.sim.control import turn_side

        obs, E = self.obs, len(self.turn)
        store = {k: np.zeros((n_steps + 1, *np.shape(v)), np.asarray(v).dtype) for k, v in obs.items()}
        ro = None
        for s in range(n_steps):
            for k in store:
                store[k][s] = obs[k]
            res = self.actor.act(obs, generator, last_turn=self.turn)
            action = np.concatenate([res.trajectory[:, None], res.candidates], axis=1).astype(np.float32)
            obs, reward, term, trunc, infos = self.envs.step(action)
            done = term | trunc
            if ro is None:
                ro = _empty(store, n_steps, E, res)
            chain = res.chain
            ro.states[s] = chain.states.transpose(0, 1).cpu().numpy()
            if ro.guided is not None:
                ro.guided[s] = chain.guided.cpu().numpy()
            ro.candidates[s], ro.predicted[s], ro.chosen[s] = res.candidates, res.scores, res.index
            ro.reward[s], ro.terminated[s], ro.truncated[s] = reward, term, trunc
            ro.scaled[s] = self.scaler(np.asarray(reward, np.float64), done)
            self.turn = np.where(done, 0, turn_side(res.trajectory)).astype(np.int8)
            for e in range(E):
                info = _env_info(infos, e, bool(done[e]))
                for k in REWARD_TERMS:
                    ro.terms[k][s, e] = info["terms"][k]
                ro.true_score[s, e] = info["true_score"]
                self.ep_return[e] += reward[e]
                self.ep_len[e] += 1
                self.ep_hit[e] |= info["collided"]
                if trunc[e]:
                    ro.final_obs[(s, e)] = {k: np.asarray(v) for k, v in infos["final_obs"][e].items()}
                if done[e]:
                    ro.episodes.append({"return": float(self.ep_return[e]), "length": int(self.ep_len[e]),
                                        "termination": info["termination"] or "timeout",
                                        "collided": bool(self.ep_hit[e])})
                    self.ep_return[e], self.ep_len[e], self.ep_hit[e] = 0.0, 0, False
        for k in store:
            store[k][n_steps] = obs[k]
        self.obs = obs
        return ro


def _empty(store: dict, S: int, E: int, res) -> Rollout:
    chain = res.chain
    n1, W, C = chain.states.shape[0], chain.states.shape[-2], chain.states.shape[-1]
    K = res.candidates.shape[1]
    z = lambda *shape: np.zeros(shape, np.float32)  # noqa: E731
    return Rollout(
        obs=store, states=z(S, E, n1, W, C), guided=None if chain.guided is None else z(S, E, W, C),
        reward=np.zeros((S, E)), scaled=np.zeros((S, E)), terminated=np.zeros((S, E), bool),
        truncated=np.zeros((S, E), bool), terms={k: np.zeros((S, E)) for k in REWARD_TERMS},
        candidates=z(S, E, K, W, 3), predicted=z(S, E, K), true_score=z(S, E, K), chosen=np.zeros((S, E), np.int64),
        chain_start=chain.start, chain_steps=chain.steps)


def episode_stats(episodes: list[dict]) -> dict:
    """Rates over the episodes that ended in the iteration (None when none did), and how well the episode
    return separates successes from failures (`return_auc`: the chance that a success out-returns a failure)."""
    n = len(episodes)
    out = {"episodes": n}
    if not n:
        return {**out, "episode_return": None, "success_rate": None, "collision_rate": None, "stuck_rate": None,
                "timeout_rate": None, "return_auc": None}
    out["episode_return"] = float(np.mean([e["return"] for e in episodes]))
    for end in ENDINGS:
        out[f"{end}_rate"] = sum(e["termination"] == end for e in episodes) / n
    out["collision_rate"] = sum(e["collided"] for e in episodes) / n
    won = [e["return"] for e in episodes if e["termination"] == "success"]
    lost = [e["return"] for e in episodes if e["termination"] != "success"]
    out["return_auc"] = (float(np.mean([(w > f) + 0.5 * (w == f) for w in won for f in lost]))
                         if won and lost else None)
    return out
