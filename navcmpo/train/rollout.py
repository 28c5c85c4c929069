"""Rollout collection for Stage 2: preallocated (S, E, ...) buffers filled from a vector env.

The policy is called once per step on the whole batch of E environments.
Finished episodes reset in the same step (gymnasium SAME_STEP autoreset), so
obs[s + 1] is the first observation of a new episode where step s ended
one; the final observation of a truncated episode is kept for bootstrapping.
Shapes: S steps per env, E envs, n+1 stored chain states, A critic
augmentations, W waypoints.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from navcmpo.train.ppo import ReturnScaler

TERMS = ("progress", "safety", "goal")
ENDINGS = ("success", "stuck", "timeout")


@dataclass
class Rollout:
    obs: dict  # rgb (S+1, E, N, H, W, 3) uint8, depth (S+1, E, H, W), goal (S+1, E, 2); [S] = after the last step
    states: np.ndarray  # (S, E, n+1, W, C) the chain's stochastic steps (Chain.states per env)
    guided: np.ndarray | None  # (S, E, W, C) the CGTR-corrected state entering the last step
    reward: np.ndarray  # (S, E) as the env gave it
    scaled: np.ndarray  # (S, E) divided by the running return std
    terminated: np.ndarray  # (S, E) bool
    truncated: np.ndarray  # (S, E) bool
    terms: dict  # progress / safety / goal (S, E), unweighted
    critic_traj: np.ndarray  # (S, E, 1+A, W, 3) the executed trajectory then its augmentations, robot frame
    critic_score: np.ndarray  # (S, E, 1+A) their scores from the scene geometry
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
    return {"terms": {k: float(src["reward_terms"][k][e]) for k in TERMS}, "critic_traj": src["critic_traj"][e],
            "critic_score": src["critic_score"][e], "collided": bool(src["collided"][e]),
            "collisions": int(src["collisions"][e]), "termination": src["termination"][e]}


def collect(envs, actor, n_steps: int, seeds: list[int], scaler: ReturnScaler, generator=None) -> Rollout:
    """Reset the E envs with `seeds`, then run `n_steps` planning steps in each."""
    obs, _ = envs.reset(seed=seeds)
    E = len(seeds)
    store = {k: np.zeros((n_steps + 1, *np.shape(v)), np.asarray(v).dtype) for k, v in obs.items()}
    ro = None
    ep_return, ep_len, ep_hit = np.zeros(E), np.zeros(E, int), np.zeros(E, bool)
    for s in range(n_steps):
        for k in store:
            store[k][s] = obs[k]
        traj, chain = actor.act(obs, generator)
        obs, reward, term, trunc, infos = envs.step(traj.cpu().numpy().astype(np.float32))
        done = term | trunc
        step_infos = [_env_info(infos, e, bool(done[e])) for e in range(E)]
        if ro is None:
            ro = _empty(store, n_steps, E, chain, step_infos[0]["critic_traj"].shape[0])
        ro.states[s] = chain.states.transpose(0, 1).cpu().numpy()
        if ro.guided is not None:
            ro.guided[s] = chain.guided.cpu().numpy()
        ro.reward[s], ro.terminated[s], ro.truncated[s] = reward, term, trunc
        ro.scaled[s] = scaler(np.asarray(reward, np.float64), done)
        for e, info in enumerate(step_infos):
            for k in TERMS:
                ro.terms[k][s, e] = info["terms"][k]
            ro.critic_traj[s, e], ro.critic_score[s, e] = info["critic_traj"], info["critic_score"]
            ep_return[e] += reward[e]
            ep_len[e] += 1
            ep_hit[e] |= info["collided"]
            if trunc[e]:
                ro.final_obs[(s, e)] = {k: np.asarray(v) for k, v in infos["final_obs"][e].items()}
            if done[e]:
                ro.episodes.append({"return": float(ep_return[e]), "length": int(ep_len[e]),
                                    "termination": info["termination"] or "timeout", "collided": bool(ep_hit[e])})
                ep_return[e], ep_len[e], ep_hit[e] = 0.0, 0, False
    for k in store:
        store[k][n_steps] = obs[k]
    return ro


def _empty(store: dict, S: int, E: int, chain, n_critic: int) -> Rollout:
    n1, W, C = chain.states.shape[0], chain.states.shape[-2], chain.states.shape[-1]
    z = lambda *shape: np.zeros(shape, np.float32)  # noqa: E731
    return Rollout(
        obs=store, states=z(S, E, n1, W, C), guided=None if chain.guided is None else z(S, E, W, C),
        reward=np.zeros((S, E)), scaled=np.zeros((S, E)), terminated=np.zeros((S, E), bool),
        truncated=np.zeros((S, E), bool), terms={k: np.zeros((S, E)) for k in TERMS},
        critic_traj=z(S, E, n_critic, W, 3), critic_score=z(S, E, n_critic), chain_start=chain.start,
        chain_steps=chain.steps)


def episode_stats(episodes: list[dict]) -> dict:
    """Rates over the episodes that ended in the iteration (None when none did)."""
    n = len(episodes)
    out = {"episodes": n}
    if not n:
        return {**out, "episode_return": None, "success_rate": None, "collision_rate": None, "stuck_rate": None,
                "timeout_rate": None}
    out["episode_return"] = float(np.mean([e["return"] for e in episodes]))
    for end in ENDINGS:
        out[f"{end}_rate"] = sum(e["termination"] == end for e in episodes) / n
    out["collision_rate"] = sum(e["collided"] for e in episodes) / n
    return out
