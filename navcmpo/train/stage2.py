"""Stage 2: PPO fine-tuning of a Stage 1 MeanFlow policy in NavEnv (the paper's `navcmpo` row).

    train_stage2(cfg, init, out, resume=False, overwrite=False, progress=True, device=None) -> out

One iteration (cleanrl / DPPO layout, STYLE.md item 8):
  1. rollout: E envs x S planning steps, all envs planned in one batch as eval
     plans (`ChainActor.act`: K candidates, CGTR, the critic's ranking, the
     turn hold), the chosen candidate's chain explored with Gaussian last
     steps; the navcmpo.sim.env rewards scaled by a running return std
     (stage2.reward_scale). Episodes run on across iterations and across
     checkpoints: the envs are reset once, and a resumed run replays each
     env's episode to where it was (navcmpo.train.envs.TrainEnv.snapshot),
     so `ckpt_every` changes nothing that is learnt;
  2. recompute: old log-probs of the executed chains and values V(o), batched;
  3. GAE(gamma, lambda) with bootstrapping at the time limit and at the
     rollout horizon; advantages normalised;
  4. update: `epochs` passes of minibatches, the clipped surrogate over the
     stochastic chain steps of the executed candidate (summed over the
     waypoints executed in one interval), 0.5 MSE value loss, BC as the KL of
     each fine-tuned step from the frozen Stage 1 step at the stored chain
     states (nats, the ratio's units; `--no-bc` drops it; `bc_share` logs its
     part of the actor gradient); V trains alone for `value_warmup_iters`
     iterations and then until its explained variance reaches
     `value_warmup_ev` (at most `value_warmup_max` more); early stop on
     approx_kl;
  5. critic adaptation (`--no-critic-update` drops it): the critic's MSE on
     the true scores of the deterministic candidates it ranked (eval's own),
     `critic_epochs` passes' worth of this iteration's states drawn from the
     last `critic_replay` iterations, in minibatches of its own.
With `stage2.train_encoder` off the Stage 1 encoders stay frozen and each stored
step is encoded once, in step 2, for every epoch.
Validation (stage2.val_every): closed-loop SR on fixed episodes in the training
scenes at iteration 0 (Stage 1's weights) and every val_every iterations;
OUT/best is the best of them, Stage 1 included, so it never validates below its init.
The policy stays in eval mode throughout (no dropout), so the rollout's and
the update's log-probs of a chain agree (ratio 1 before the first step).
`out` is a checkpoint directory that `eval` and `profile` load (method
`navcmpo`, config = the Stage 1 checkpoint's with this run's `stage2`
section, lineage to the Stage 1 checkpoint) plus `metrics.jsonl` (and its TensorBoard events, navcmpo.train.tb).
Under torchrun each rank collects its own rollouts and gradients are
averaged as in Stage 1.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from navcmpo.config import OBSERVATION_KEYS
from navcmpo.errors import NavcmpoError
from navcmpo.models.heads import Condition
from navcmpo.train import distributed as dist_utils
from navcmpo.train.ppo import (ChainActor, ReturnScaler, candidate_subset, explained_variance, gae, obs_tensors,
                               policy_loss, rank_correlation)
from navcmpo.train.rollout import Collector, episode_stats
from navcmpo.train.tb import Curves

METHOD = "navcmpo"
BEST = "best"  # OUT/best: the checkpoint of the run that validated best (stage2.val_every)
# stage2 keys a resumed run may change: how long and how fast, never what is learnt
_RESUMABLE = ("iters", "threads", "async_envs", "ckpt_every", "val_workers")


def fine_tunable_methods() -> list[str]:
    """The methods whose generator has a chain Stage 2 can fine-tune (rows of navcmpo.methods)."""
    from navcmpo.methods import METHODS
    from navcmpo.models.generators import GENERATORS

    return [m for m, row in METHODS.items() if GENERATORS[row.generator].fine_tunable]


def load_init(init, device: str):
    """(policy, its config, its config.json) of the Stage 1 checkpoint `init`, checked to have a MeanFlow chain."""
    from navcmpo.models.checkpoint import load_policy, read_checkpoint_meta

    init = Path(init)
    if not init.is_dir():
        raise NavcmpoError(f"--init {init}: no such checkpoint directory; give one written by `navcmpo train stage1`")
    doc = read_checkpoint_meta(init)
    policy, ckpt_cfg = load_policy(init, device)
    if not policy.generator.fine_tunable:
        raise NavcmpoError(f"--init {init} is a {ckpt_cfg.generator.method} checkpoint; Stage 2 fine-tunes a MeanFlow "
                           f"chain: give a checkpoint of {' or '.join(fine_tunable_methods())}")
    return policy, ckpt_cfg, doc




def run_config(cfg, ckpt_cfg):
    """The Stage 1 checkpoint's config (network, labels, plan) with this run's stage2 section, seed,
    scene files and episode rules (sim), the observation keys of sim kept from the checkpoint."""
    sim = cfg.sim.model_copy(update={k: getattr(ckpt_cfg.sim, k) for k in OBSERVATION_KEYS})
    return ckpt_cfg.model_copy(update={"stage2": cfg.stage2.model_copy(deep=True), "seed": cfg.seed, "sim": sim,
                                       "scene_files": cfg.scene_files.model_copy(deep=True)}, deep=True)


def seed_of(*keys: int) -> int:
    return int(np.random.SeedSequence([int(k) for k in keys]).generate_state(1)[0]) & 0x7FFF_FFFF


def train_stage2(cfg, init, out, *, resume: bool = False, overwrite: bool = False, progress: bool = True,
                 device: str | None = None, scenes: list[dict] | None = None, validator=None) -> Path:
    """Fine-tune the checkpoint `init` with cfg.stage2 on cfg.stage2.robot; returns the checkpoint dir `out`.

    `scenes`: reset options of the training episodes (default: `envs.training_scenes` of cfg.stage2).
    `validator(cfg, robot, scenes) -> validate(checkpoint_dir) -> SR`: what stage2.val_every runs
    (navcmpo.eval.validation.make_validator; training does not import evaluation).
    """
    from navcmpo.train.stage1 import _device

    out, device = Path(out), _device(device)
    started_group = dist_utils.current().world == 1
    info = dist_utils.init_distributed(device)
    if device == "cuda":
        device = f"cuda:{info.local_rank}"
    run = None
    try:
        run = _Stage2Run(cfg, Path(init), out, info, device, resume, overwrite, scenes, validator)
        run.loop(progress)
        return out
    finally:
        if run is not None:
            run.close()
        if started_group:
            dist_utils.shutdown()


class _Stage2Run:
    def __init__(self, cfg, init: Path, out: Path, info, device: str, resume: bool, overwrite: bool, scenes,
                 validator):
        from navcmpo.artifacts import parent_ref
        from navcmpo.models.value import ValueNet
        from navcmpo.sim.mesh_scenes import cache_root, prepare_scene_files, scene_parents
        from navcmpo.sim.robots import get_robot
        from navcmpo.train.envs import make_vector_env, training_scenes
        from navcmpo.train.stage1 import prepare_out

        s2 = cfg.stage2
        if s2.threads:
            torch.set_num_threads(s2.threads)
        self.out, self.info, self.device = out, info, device
        self.ref, ckpt_cfg, init_doc = load_init(init, device)
        self.cfg = run_config(cfg, ckpt_cfg)
        self.parents = [parent_ref(str(init), init_doc)]
        # scenes from files (--scene-file) join the training pool; bad files fail before anything is written
        files = prepare_scene_files(self.cfg, cache_root(out), get_robot(s2.robot))
        self.parents += scene_parents(files)
        if info.main:
            prepare_out(out, resume, overwrite)
            if not resume:
                import shutil

                shutil.rmtree(out / BEST, ignore_errors=True)  # an overwritten run's best is not this run's
        state = self._check_resume() if resume else None
        for p in self.ref.parameters():
            p.requires_grad_(False)
        self.policy = _copy_policy(self.ref, self.cfg)
        if s2.critic_fork:
            self.policy.fork_critic()
            self.cfg = self.policy.cfg  # the checkpoint's config says the critic has its own decoder
        elif self.policy.critic_decoder is not None:
            raise NavcmpoError(f"--init {init} has a forked critic (its own decoder); stage2.critic_fork=false "
                               "cannot share it back: fine-tune it with critic_fork on, or start from a Stage 1 checkpoint")
        # frozen encoders: the policy's, the reference's and the value's copy stay equal, so one
        # Condition per stored step (computed in _recompute) serves all three
        self.frozen = not s2.train_encoder
        if self.frozen:
            self.policy.obs_encoder.requires_grad_(False)
            self.policy.goal_embed.requires_grad_(False)
        self._conds = None
        torch.manual_seed(self.cfg.seed)
        self.value = ValueNet.from_policy(self.policy, s2.value_hidden)
        dist_utils.broadcast_module(self.value)
        self.actor = ChainActor(self.policy, self.ref, s2)
        self.actor_on = False  # set once the value-only warm-up is over
        self.replay: list = []  # (Condition, candidates z, true scores) of the last critic_replay iterations
        if self.actor.k_ft < 1:
            raise NavcmpoError("stage2.ft_steps = 0 leaves no chain step to fine-tune; set it to 1 or more (or null = all)")
        critic = set(self.policy.critic_decoder.parameters()) if self.policy.critic_decoder is not None else set()
        groups = [{"params": [p for p in self.policy.parameters() if p.requires_grad and p not in critic], "lr": s2.lr_actor},
                  {"params": [p for p in self.value.parameters() if p.requires_grad], "lr": s2.lr_value}]
        if critic:
            groups.append({"params": [p for p in self.policy.critic_decoder.parameters()], "lr": s2.lr_critic})
        self.opt = torch.optim.Adam(groups)
        self.scaler = ReturnScaler(s2.envs, s2.gamma, on=s2.reward_scale)
        self.it = self._restore(state) if state is not None else 0
        self.last_saved = self.it or None
        self.metrics = out / "metrics.jsonl"
        if info.main:
            from navcmpo.train.stage1 import truncate_metrics

            out.mkdir(parents=True, exist_ok=True)
            truncate_metrics(self.metrics, self.it)
        self.curves = Curves(out if info.main else None, self.it)
        pool = training_scenes(s2.families, self.cfg.seed, s2.scenes_per_family) if s2.families else []
        choices = scenes or pool + [{"spec": spec} for spec in files]
        if not choices:
            raise NavcmpoError("no training scenes: stage2.families is empty and no --scene-file was given")
        self.init = init
        self.validate = None
        if s2.val_every:
            if validator is None:
                raise NavcmpoError("stage2.val_every needs a validator: pass validator=navcmpo.eval.validation."
                                   "make_validator to train_stage2 (the CLI does), or set stage2.val_every=null")
            self.validate = validator(self.cfg, s2.robot, choices)
        self.best = state["meta"].get("best") if state is not None else None  # {"iter", "val_success_rate"}
        self.envs = make_vector_env(self.cfg, s2.robot, choices, s2.envs, s2.async_envs, self.actor.candidates)
        self.collector = Collector(self.envs, self.actor, self.scaler)
        if state is not None and "collector" in state["meta"]:  # every env continues its episode
            self.collector.restore({k[len("collector/"):]: v.numpy() for k, v in state["tensors"].items()
                                    if k.startswith("collector/")}, state["meta"]["collector"])
            self.replay = _unpack_replay(state["tensors"], state["meta"].get("replay", 0), device)

    def close(self) -> None:
        self.envs.close()
        self.curves.close()

    # ------------------------------------------------------------ resume
    def _check_resume(self) -> dict:
        from navcmpo.artifacts.lineage import recipe_config
        from navcmpo.models.checkpoint import load_trainer_state, read_checkpoint_meta

        doc = read_checkpoint_meta(self.out)
        if doc["method"] != METHOD:
            raise NavcmpoError(f"{self.out} holds a {doc['method']} checkpoint, not a Stage 2 run; use a new --out")
        if [p.get("id") for p in doc.get("parents", [])] != [p["id"] for p in self.parents]:
            raise NavcmpoError(f"{self.out} was fine-tuned from another --init; resume with the same --init or a new --out")
        strip = lambda d: {k: v for k, v in recipe_config(d).items() if k not in _RESUMABLE}  # noqa: E731
        if strip(doc["config"].get("stage2", {})) != strip(self.cfg.stage2.model_dump(mode="json")):
            raise NavcmpoError(f"{self.out} was trained with other stage2 settings; resume with the same ones "
                               "(only --iters may change) or use a new --out")
        state = load_trainer_state(self.out)
        if state is None:
            raise NavcmpoError(f"{self.out} has no trainer state (trainer_state.*); it cannot be resumed, use a new --out")
        if state["meta"]["iteration"] >= self.cfg.stage2.iters:
            raise NavcmpoError(f"{self.out} is already at iteration {state['meta']['iteration']} of "
                               f"{self.cfg.stage2.iters}; raise --iters to train further")
        return state

    def _restore(self, state: dict) -> int:
        from navcmpo.models.checkpoint import _load_tensors
        from navcmpo.train.state import load_optimizer_state

        t, meta = state["tensors"], state["meta"]
        self.policy.load_state_dict(_load_tensors(self.out / "model.safetensors"))
        self.value.load_state_dict({k[len("value/"):]: v for k, v in t.items() if k.startswith("value/")})
        load_optimizer_state(self.opt, {k: v for k, v in t.items() if k.startswith("optim/")}, meta["optimizer"])
        self.scaler = ReturnScaler(self.cfg.stage2.envs, self.cfg.stage2.gamma, meta["scaler"],
                                   on=self.cfg.stage2.reward_scale)
        self.actor_on = bool(meta.get("actor_on", meta["iteration"] >= self.cfg.stage2.value_warmup_iters))
        return int(meta["iteration"])

    def save(self, finished: bool) -> None:
        from navcmpo.models.checkpoint import save_checkpoint
        from navcmpo.train.state import optimizer_state

        if self.info.main:
            tensors, opt_meta = optimizer_state(self.opt)
            tensors.update({f"value/{k}": v for k, v in self.value.state_dict().items()})
            meta = {"iteration": self.it, "optimizer": opt_meta, "scaler": self.scaler.state(), "world": self.info.world,
                    "actor_on": self.actor_on, "best": self.best}
            if self.collector.started:  # the running episodes and the critic's replay: a boundary changes nothing
                env_t, meta["collector"] = self.collector.state()
                tensors.update({f"collector/{k}": torch.from_numpy(v) for k, v in env_t.items()})
                tensors.update(_pack_replay(self.replay))
                meta["replay"] = len(self.replay)
            save_checkpoint(self.out, self.policy, self.cfg, self.policy.stats, {"tensors": tensors, "meta": meta},
                            iteration=self.it, parents=self.parents, finished=finished, method=METHOD)
            self.last_saved = self.it
        dist_utils.barrier()

    # ------------------------------------------------------------ the loop
    def loop(self, progress: bool) -> None:
        from tqdm import tqdm

        s2 = self.cfg.stage2
        bar = tqdm(total=s2.iters, initial=self.it, disable=not (progress and self.info.main), desc="stage2", unit="it")
        val = None
        if self.validate is not None and self.it == 0 and self.best is None:
            # Stage 1's weights are the first candidate for `best` (the forked critic scores as Stage 1's)
            self.save(finished=False)
            if self.info.main:
                val = self._validation_row(0, 0)
        while self.it < s2.iters:
            row = self.iteration()
            self.it += 1
            if self.info.main:  # written before the checkpoint: a run killed after it resumes with the row
                with self.metrics.open("a") as fh:
                    fh.write(json.dumps(row) + "\n")
                self.curves.row(row)
            if self.it % s2.ckpt_every == 0 or self.it == s2.iters:
                self.save(finished=self.it == s2.iters)
                if self.validate is not None and (self.it % s2.val_every == 0 or self.it == s2.iters) and self.info.main:
                    val = self._validation_row(self.it, row["env_steps"])
            bar.set_postfix({"return": _fmt(row["episode_return"]), "SR": _fmt(row["success_rate"]),
                             "kl": _fmt(row.get("approx_kl")), "clip": _fmt(row.get("clipfrac")),
                             "val": _fmt(val), "sps": f"{row['steps_per_s']:.1f}"}, refresh=False)
            bar.update(1)
        bar.close()

    def _validation_row(self, it: int, env_steps: int) -> float:
        """Validate the checkpoint just saved, log the row (iter, env_steps, val_success_rate), keep the best."""
        sr = self.validate(str(self.out))
        with self.metrics.open("a") as fh:
            fh.write(json.dumps({"iter": it, "env_steps": env_steps, "val_success_rate": sr}) + "\n")
        self.curves.row({"iter": it, "val_success_rate": sr})
        self._keep_best(sr)
        return sr

    def _keep_best(self, sr: float) -> None:
        """OUT/best: a copy of the checkpoint that validated best so far (ties keep the earlier one)."""
        import shutil

        if self.best is not None and not sr > self.best["val_success_rate"]:
            return
        self.best = {"iter": self.it, "val_success_rate": sr}
        best = self.out / BEST
        tmp = best.with_name(best.name + ".partial")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        for name in ("model.safetensors", "config.json"):
            shutil.copy2(self.out / name, tmp / name)
        shutil.rmtree(best, ignore_errors=True)
        tmp.rename(best)
        self.save(finished=self.it == self.cfg.stage2.iters)  # the trainer state records the best

    def iteration(self) -> dict:
        s2, seed, rank = self.cfg.stage2, self.cfg.seed, self.info.rank
        t0 = time.perf_counter()
        gen = torch.Generator(device=self.device).manual_seed(seed_of(seed, self.it, rank, 0))
        if not self.collector.started:  # once per run: a resumed run restored its envs' episodes
            self.collector.reset([seed_of(seed, rank, 1, e) for e in range(s2.envs)])
        ro = self.collector.collect(s2.steps_per_env, gen)
        t1 = time.perf_counter()
        if not np.isfinite(ro.reward).all():
            self._stop("reward", {"reward_min": float(np.nanmin(ro.reward))})
        logp_old, values, next_values = self._recompute(ro)
        t2 = time.perf_counter()
        adv, ret = gae(ro.scaled, values, next_values, ro.terminated, ro.truncated, s2.gamma, s2.gae_lambda)
        ev = explained_variance(values.ravel(), ret.ravel())
        warm = self._warm(ev)
        terms = self._update(ro, logp_old, adv, ret, warm)
        t3 = time.perf_counter()
        if s2.critic_update:
            terms.update(self._critic_update(ro.reward.size))
        t4 = time.perf_counter()
        n = ro.reward.size * self.info.world
        return {"iter": self.it + 1, "env_steps": (self.it + 1) * n, **episode_stats(ro.episodes),
                "reward": float(ro.reward.mean()), **{k: float(v.mean()) for k, v in ro.terms.items()},
                **terms, "explained_variance": ev, "value_warmup": warm, **ranking_stats(ro),
                "logp_old_min": float(logp_old.min()), "logp_old_max": float(logp_old.max()),
                "sigma": self.actor.sigma, "rollout_s": t1 - t0, "logprob_s": t2 - t1, "update_s": t3 - t2,
                "critic_s": t4 - t3, "steps_per_s": n / max(t1 - t0, 1e-9)}

    def _warm(self, ev: float) -> bool:
        """Whether this iteration trains V only: the first value_warmup_iters, then while the explained
        variance is below value_warmup_ev (at most value_warmup_max more); once over, over for good."""
        s2 = self.cfg.stage2
        if not self.actor_on:
            gate = s2.value_warmup_ev is not None and not ev >= s2.value_warmup_ev
            self.actor_on = self.it >= s2.value_warmup_iters and not (gate and self.it < s2.value_warmup_iters + s2.value_warmup_max)
        return not self.actor_on

    # ------------------------------------------------------------ batches of stored steps
    def _obs(self, ro, flat_idx, which=None) -> tuple:
        """Observation tensors of flat (step, env) indices (of obs[0..S-1], or of `which` steps)."""
        S, E = ro.shape
        src = {k: v[: S] if which is None else v for k, v in ro.obs.items()}
        return obs_tensors({k: v.reshape(-1, *v.shape[2:])[flat_idx] for k, v in src.items()}, self.device)

    def _chain(self, ro, flat_idx):
        from navcmpo.models.generators import Chain

        S, E = ro.shape
        states = torch.from_numpy(ro.states.reshape(S * E, *ro.states.shape[2:])[flat_idx]).to(self.device)
        guided = None if ro.guided is None else torch.from_numpy(ro.guided.reshape(S * E, *ro.guided.shape[2:])[flat_idx]).to(self.device)
        return Chain(states.transpose(0, 1), guided, ro.chain_start, ro.chain_steps)

    def _value(self, obs_t, cond=None) -> torch.Tensor:
        """V of observation tensors; from their (frozen-encoder) Condition where the encoders are frozen."""
        if not self.frozen:
            return self.value(*obs_t)
        return self.value.from_condition(cond if cond is not None else self.policy.encode(*obs_t))

    @torch.no_grad()
    def _recompute(self, ro):
        """Old log-probs (S, E, K), values (S, E) and next-state values (S, E) of a rollout, batched.
        With frozen encoders the Conditions of the stored steps are kept for the update."""
        S, E = ro.shape
        mb = self.cfg.stage2.minibatch
        logp, values, conds = [], [], []
        for idx in np.array_split(np.arange(S * E), max(1, math.ceil(S * E / mb))):
            obs_t = self._obs(ro, idx)
            cond = self.policy.encode(*obs_t)
            conds.append(cond)
            logp.append(self.actor.log_prob(cond, self._chain(ro, idx)).cpu().numpy())
            values.append(self._value(obs_t, cond).cpu().numpy())
        cond_all = Condition(torch.cat([c.memory for c in conds]), torch.cat([c.goal for c in conds]))
        if self.frozen:
            self._conds = cond_all
        if self.cfg.stage2.critic_update:  # eval's candidates at these states, with their true scores
            cands = torch.from_numpy(ro.candidates.reshape(S * E, *ro.candidates.shape[2:])).to(self.device)
            score = torch.from_numpy(ro.true_score.reshape(S * E, -1)).to(self.device)
            plain = Condition(cond_all.memory, cond_all.goal)
            self.replay = (self.replay + [(plain, self.policy.normalize(cands), score)])[-self.cfg.stage2.critic_replay:]
        values = np.concatenate(values).reshape(S, E)
        last = self._value(obs_tensors({k: v[S] for k, v in ro.obs.items()}, self.device)).cpu().numpy()
        next_values = np.concatenate([values[1:], last[None]])
        for (s, e), final in ro.final_obs.items():  # the time limit: bootstrap from where the episode ended
            next_values[s, e] = float(self._value(obs_tensors({k: v[None] for k, v in final.items()}, self.device))[0])
        return np.concatenate(logp).reshape(S, E, -1), values, next_values

    def _update(self, ro, logp_old, adv, ret, warm: bool) -> dict:
        s2 = self.cfg.stage2
        S, E = ro.shape
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        dev = self.device
        flat = lambda a: torch.as_tensor(a.reshape(S * E, *a.shape[2:]), dtype=torch.float32, device=dev)  # noqa: E731
        batch = {"logp_old": flat(logp_old), "adv": flat(adv), "ret": flat(ret)}
        disc = self.actor.denoise_discount(s2.gamma_denoise).to(dev)
        perm_gen = torch.Generator().manual_seed(seed_of(self.cfg.seed, self.it, self.info.rank, 2))
        sums: dict = {}
        first_dev = None
        epochs = 0
        for _ in range(s2.epochs):
            epochs += 1
            stop = False
            for idx in torch.randperm(S * E, generator=perm_gen).split(s2.minibatch):
                terms = self._minibatch(ro, idx.numpy(), batch, disc, warm, share=first_dev is None)
                if first_dev is None and "ratio_max" in terms:
                    first_dev = max(abs(terms["ratio_max"] - 1), abs(terms["ratio_min"] - 1))
                for k, v in terms.items():
                    sums.setdefault(k, []).append(v)
                kl = terms.get("approx_kl")
                if kl is not None and s2.target_kl is not None:
                    kl = float(dist_utils.all_reduce_mean(torch.tensor([kl], dtype=torch.float64))[0])
                    stop = kl > s2.target_kl
                if stop:
                    break
            if stop:
                break
        out = {k: float(np.mean(v)) for k, v in sums.items() if not k.startswith("ratio_") and not k.startswith("logp_")}
        for k in ("ratio_min", "logp_new_min"):
            if k in sums:
                out[k] = float(np.min(sums[k]))
        for k in ("ratio_max", "logp_new_max"):
            if k in sums:
                out[k] = float(np.max(sums[k]))
        if "ratio_mean" in sums:
            out["ratio_mean"] = float(np.mean(sums["ratio_mean"]))
        out.update(epochs=epochs, value_warmup=warm, ratio_first_dev=first_dev)
        return out

    def _minibatch(self, ro, idx, batch, disc, warm: bool, share: bool = False) -> dict:
        """One PPO step on the stored steps `idx`: value loss, and after the warm-up the clipped surrogate and
        BC. `share`: also measure BC's part of the actor gradient (two more backward passes)."""
        s2 = self.cfg.stage2
        b = {k: v[idx] for k, v in batch.items()}
        if self.frozen:  # the Conditions kept by _recompute; no observation is read again
            rows = torch.from_numpy(idx).to(self.device)
            obs_t, cond = None, Condition(self._conds.memory[rows], self._conds.goal[rows])
        else:
            obs_t, cond = self._obs(ro, idx), None
        value_loss = 0.5 * (self._value(obs_t, cond) - b["ret"]).pow(2).mean()
        loss = s2.value_coef * value_loss
        terms = {"value_loss": value_loss.item()}
        actor_params = self.opt.param_groups[0]["params"]
        if not warm:
            cond = cond if cond is not None else self.policy.encode(*obs_t)
            chain = self._chain(ro, idx)
            means = self.actor.step_means(cond, chain)
            pg, diag = policy_loss(self.actor.log_prob(cond, chain, means), b["logp_old"], b["adv"], disc, s2.clip)
            loss = loss + pg
            terms.update(policy_loss=pg.item(), **diag)
            if s2.bc:
                with torch.no_grad():
                    ref_cond = cond if self.frozen else self.ref.encode(*obs_t)
                bc = self.actor.bc_loss(means, ref_cond, chain)
                loss = loss + s2.w_bc * bc
                terms["bc_loss"] = bc.item()
                if share:
                    terms["bc_share"] = _gradient_share(s2.w_bc * bc, pg, actor_params)
        terms["loss"] = loss.item()
        bad = {k: v for k, v in terms.items() if not math.isfinite(v)}
        if bad:
            self._stop("loss", bad)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        dist_utils.all_reduce_gradients(self.policy)
        dist_utils.all_reduce_gradients(self.value)
        if not warm:
            terms["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(actor_params, s2.grad_clip))
        terms["grad_norm_value"] = float(torch.nn.utils.clip_grad_norm_(self.opt.param_groups[1]["params"], s2.grad_clip))
        self._step(groups=(0, 1))
        return terms

    def _step(self, groups: tuple) -> None:
        """An optimiser step of the given param groups only (Adam skips parameters without a gradient: the
        other groups' gradients are cleared first, so the PPO step never moves the critic nor the reverse)."""
        for g, group in enumerate(self.opt.param_groups):
            if g not in groups:
                for p in group["params"]:
                    p.grad = None
        self.opt.step()

    def _critic_update(self, n_new: int) -> dict:
        """The critic's regression on eval's candidates and their true scores: critic_epochs x n_new states
        (this iteration's count) drawn without replacement from the replay of the last critic_replay
        iterations, critic_minibatch states a step, critic_candidates of each state's K."""
        s2 = self.cfg.stage2
        gen = torch.Generator().manual_seed(seed_of(self.cfg.seed, self.it, self.info.rank, 4))
        pool = sum(len(r[2]) for r in self.replay)
        w = s2.w_critic if s2.w_critic is not None else self.cfg.stage1.w_critic
        group = 2 if len(self.opt.param_groups) > 2 else 0  # a forked critic has a group of its own
        losses, norms = [], []
        for _ in range(s2.critic_epochs):
            rows = torch.randperm(pool, generator=gen)[:n_new]
            for part in rows.split(s2.critic_minibatch):
                loss = self.actor.critic_loss(*self._replayed(part, gen))
                self.opt.zero_grad(set_to_none=True)
                (w * loss).backward()
                dist_utils.all_reduce_gradients(self.policy)
                norms.append(float(torch.nn.utils.clip_grad_norm_(self.opt.param_groups[group]["params"], s2.grad_clip)))
                self._step(groups=(group,))
                losses.append(loss.item())
        if not all(math.isfinite(v) for v in losses):
            self._stop("loss", {"critic_loss": float(np.mean(losses))})
        return {"critic_loss": float(np.mean(losses)), "grad_norm_critic": float(np.mean(norms)),
                "critic_steps": len(losses)}

    def _replayed(self, rows: torch.Tensor, generator) -> tuple:
        """(Condition, candidates z (n, K, W, C), true scores (n, K)) of replay rows (indices into the
        concatenated replay), K at most stage2.critic_candidates."""
        sizes = torch.tensor([len(r[2]) for r in self.replay])
        which = torch.bucketize(rows, sizes.cumsum(0), right=True)
        local = rows - torch.cat([sizes.new_zeros(1), sizes.cumsum(0)[:-1]])[which]
        parts = [(self.replay[i], local[which == i].to(self.device)) for i in range(len(self.replay)) if (which == i).any()]
        cond = Condition(torch.cat([r[0].memory[j] for r, j in parts]), torch.cat([r[0].goal[j] for r, j in parts]))
        z, score = torch.cat([r[1][j] for r, j in parts]), torch.cat([r[2][j] for r, j in parts])
        return (cond, *candidate_subset(z, score, self.cfg.stage2.critic_candidates, generator))

    def _stop(self, what: str, values: dict) -> None:
        shown = ", ".join(f"{k}={v:.4g}" for k, v in values.items())
        kept = (f"the last good checkpoint in {self.out} is from iteration {self.last_saved}" if self.last_saved
                else "no checkpoint was written yet")
        raise NavcmpoError(f"{what} is not finite at iteration {self.it + 1} ({shown}); training stopped, {kept}; "
                           "lower stage2.lr_actor or stage2.sigma, or check the reward")


def _gradient_share(bc: torch.Tensor, pg: torch.Tensor, params: list) -> float:
    """|grad BC| / (|grad BC| + |grad PPO|) over the actor's parameters: how much of the actor's update BC is."""
    params = [p for p in params if p.requires_grad]
    norm = lambda grads: math.sqrt(sum(float(g.pow(2).sum()) for g in grads if g is not None))  # noqa: E731
    g_bc = norm(torch.autograd.grad(bc, params, retain_graph=True, allow_unused=True))
    g_pg = norm(torch.autograd.grad(pg, params, retain_graph=True, allow_unused=True))
    return g_bc / (g_bc + g_pg) if g_bc + g_pg > 0 else 0.0


def ranking_stats(ro) -> dict:
    """How the critic ranked this iteration's candidates (held out: it has not trained on these states yet).
    critic_rank_corr: Spearman over each state's K; critic_rank_corr_wide: over states whose true scores span
    more than 0.2 (where the choice matters); chosen_score_gap / random_score_gap: the true score left on the
    table by the critic's choice and, on average, by a random one."""
    S, E = ro.shape
    pred, true = ro.predicted.reshape(S * E, -1), ro.true_score.reshape(S * E, -1)
    wide = np.ptp(true, axis=1) > 0.2
    chosen = np.take_along_axis(true, ro.chosen.reshape(S * E, 1), 1)[:, 0]
    return {"critic_rank_corr": rank_correlation(pred, true),
            "critic_rank_corr_wide": rank_correlation(pred[wide], true[wide]) if wide.any() else None,
            "wide_states": float(wide.mean()),
            "chosen_score_gap": float((true.max(1) - chosen).mean()),
            "random_score_gap": float((true.max(1) - true.mean(1)).mean())}


def _pack_replay(replay: list) -> dict:
    out = {}
    for i, (cond, z, score) in enumerate(replay):
        out.update({f"replay/{i}/memory": cond.memory, f"replay/{i}/goal": cond.goal, f"replay/{i}/z": z,
                    f"replay/{i}/score": score})
    return out


def _unpack_replay(tensors: dict, n: int, device) -> list:
    t = lambda i, k: tensors[f"replay/{i}/{k}"].to(device)  # noqa: E731
    return [(Condition(t(i, "memory"), t(i, "goal")), t(i, "z"), t(i, "score")) for i in range(n)]


def _copy_policy(ref, cfg):
    """A trainable copy of the frozen reference policy, with the run's config."""
    from navcmpo.models.policy import build_policy

    build_cfg = cfg.model_copy(deep=True)
    build_cfg.model.rgb_weights = build_cfg.model.depth_weights = None  # the weights come from `ref`
    policy = build_policy(build_cfg, ref.stats).to(ref.device)
    policy.load_state_dict(ref.state_dict())
    policy.cfg = cfg
    return policy.eval()


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.3g}"
