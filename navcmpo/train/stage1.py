"""Stage 1: supervised pre-training of any method (paper eq. Stage1), one loop for all.

    train_stage1(cfg, data, out, resume=False, overwrite=False, progress=True) -> out

`out` becomes a checkpoint directory (navcmpo.models.checkpoint) plus
`metrics.jsonl` (one JSON object per logged iteration; with tensorboard installed
the same rows as event files, navcmpo.train.tb). AdamW, linear warmup
then linear decay to lr_end_factor, gradient clipping, optional EMA (its
weights are the saved model). Checkpoints every ckpt_every iterations and at
the end. `resume` continues from `out` and reproduces the uninterrupted loss
curve: the data order and the items' own randomness are pure functions of
(seed, iteration) (`BatchOrder`, `_SeededBatches`, with any num_workers), and
the RNG states, optimizer and scheduler are restored.
Under torchrun each rank takes its slice of every global batch and gradients
are averaged by hand (navcmpo.train.distributed explains why no DDP wrapper).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from navcmpo.config import observation_mismatch
from navcmpo.errors import NavcmpoError
from navcmpo.models import checkpoint
from navcmpo.train import distributed as dist_utils
from navcmpo.train.tb import Curves
from navcmpo.train.state import EMA, load_optimizer_state, optimizer_state, rng_state, set_rng_state


def lr_factor(it: int, warmup: int, total: int, end_factor: float) -> float:
    """Multiplier of the base LR before update `it` (0-based): linear warmup, then linear decay."""
    if warmup and it < warmup:
        return (it + 1) / warmup
    span = max(total - warmup, 1)
    return 1.0 - (1.0 - end_factor) * min((it - warmup) / span, 1.0)


class BatchOrder:
    """Item indices of iteration i: epochs of seeded permutations, each rank its slice of the global batch.

    `repeats` (n_items,) ints: how often each item appears in an epoch (1 for all when None).
    """

    def __init__(self, n_items: int, batch: int, seed: int, rank: int = 0, world: int = 1,
                 repeats: np.ndarray | None = None):
        self.batch, self.seed, self.rank, self.world = batch, seed, rank, world
        self.items = np.arange(n_items) if repeats is None else np.repeat(np.arange(n_items), repeats)
        self.n = len(self.items)
        self._perms: dict[int, np.ndarray] = {}

    def _perm(self, epoch: int) -> np.ndarray:
        if epoch not in self._perms:
            self._perms = {epoch: self.items[np.random.default_rng([self.seed, epoch]).permutation(self.n)]}
        return self._perms[epoch]

    def indices(self, it: int) -> list[int]:
        start = (it * self.world + self.rank) * self.batch
        pos = np.arange(start, start + self.batch)
        return [int(self._perm(int(p // self.n))[p % self.n]) for p in pos]


class _Batches(torch.utils.data.Sampler):
    """Batches of (iteration, item) keys for iterations [start, stop)."""

    def __init__(self, order: BatchOrder, start: int, stop: int):
        self.order, self.start, self.stop = order, start, stop

    def __iter__(self):
        return ([(i, j) for j in self.order.indices(i)] for i in range(self.start, self.stop))

    def __len__(self) -> int:
        return self.stop - self.start


class _SeededBatches(torch.utils.data.Dataset):
    """Reseeds the dataset's item randomness (goal sampling) from (seed, iteration, rank) before each batch.

    So a batch's content depends only on its iteration, in the main process or
    in any DataLoader worker, and a resumed run sees the same batches.
    """

    def __init__(self, inner, seed: int, rank: int):
        self.inner, self.seed, self.rank = inner, seed, rank

    def __len__(self) -> int:
        return len(self.inner)

    def __getitems__(self, keys) -> list[dict]:
        self.inner.reseed([self.seed, keys[0][0], self.rank])
        return self.inner.__getitems__([j for _, j in keys])

    def __getitem__(self, key) -> dict:
        return self.__getitems__([key])[0]


def check_store(cfg, data: Path) -> list[dict]:
    """Fail before training on a store without labels or with other image sizes; return parent refs."""
    from navcmpo.artifacts import open_zarr, parent_ref

    group = open_zarr(data, "navcmpo.episodes")
    subgroups = dict(group.groups())
    if "labels" not in subgroups:
        raise NavcmpoError(f"{data} has no labels; run `navcmpo data label {data}` before training")
    h, w = group["frames/rgb"].shape[1:3]
    if (h, w) != (cfg.sim.image_height, cfg.sim.image_width):
        made = (dict(group.attrs).get("config") or {}).get("preset")
        raise NavcmpoError(f"{data} holds {h}x{w} images but the config expects {cfg.sim.image_height}x"
                           f"{cfg.sim.image_width}; train with the store's preset (--preset {made}) or set "
                           f"sim.image_height/sim.image_width to {h}/{w}")
    return [parent_ref(str(data), dict(group.attrs)), parent_ref(str(data / "labels"), dict(subgroups["labels"].attrs))]


def prepare_out(out: Path, resume: bool, overwrite: bool) -> None:
    if resume:
        return
    existing = checkpoint.existing_files(out)
    if existing and not overwrite:
        raise NavcmpoError(f"{out} already holds a checkpoint; pass --resume to continue it or --overwrite to replace it")
    for f in existing:
        f.unlink()


def check_same_training(cfg, out: Path) -> None:
    """Refuse to continue or keep the checkpoint `out` for `cfg` when it was trained with another method, preset,
    model or observations (a chain that keeps finished steps must not keep another recipe's)."""
    doc = checkpoint.read_checkpoint_meta(out)
    old = doc["config"]
    if doc["method"] != cfg.generator.method or old.get("preset") != cfg.preset:
        raise NavcmpoError(f"{out} holds a {doc['method']} checkpoint of preset {old.get('preset')}, not "
                           f"{cfg.generator.method}/{cfg.preset}: use the same --method and --preset or a new --out")
    stored = checkpoint.stored_config(doc, out)
    if stored.model != cfg.model or stored.labels.waypoints != cfg.labels.waypoints:
        raise NavcmpoError(f"{out} was trained with another model config; use the same config or a new --out")
    if mismatch := observation_mismatch(stored.sim, cfg.sim):
        raise NavcmpoError(f"{out} was trained on other observations ({mismatch}); "
                           "use the checkpoint's sim settings (--set sim.KEY=VALUE) or a new --out")


def check_resume(cfg, out: Path) -> dict:
    """The stored trainer state of `out`, after checking it was trained with the same method, preset, model."""
    check_same_training(cfg, out)
    state = checkpoint.load_trainer_state(out)
    if state is None:
        raise NavcmpoError(f"{out} has no trainer state; it cannot be resumed, train into a new --out")
    if state["meta"]["iteration"] >= cfg.stage1.iters:
        raise NavcmpoError(f"{out} is already at iteration {state['meta']['iteration']} of {cfg.stage1.iters}; "
                           "raise --iters to train further")
    return state


def make_optimizer(policy, cfg):
    s1 = cfg.stage1
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=s1.lr, weight_decay=s1.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda it: lr_factor(it, s1.warmup_iters, s1.iters, s1.lr_end_factor))
    return opt, sched


def train_step(policy, batch: dict, opt, sched, grad_clip: float, scorer=None) -> dict:
    """One update; gradients averaged over ranks. Returns the (rank-averaged) loss terms.

    A non-finite loss on any rank returns terms with loss = nan before any update.
    """
    opt.zero_grad(set_to_none=True)
    loss, terms = policy.compute_loss(batch, scorer)
    keys = sorted(terms)
    mean = dist_utils.all_reduce_mean(torch.tensor([terms[k] for k in keys], dtype=torch.float64, device=loss.device))
    terms = dict(zip(keys, mean.tolist()))
    if not all(math.isfinite(v) for v in terms.values()):
        return {**terms, "loss": float("nan")}
    loss.backward()
    dist_utils.all_reduce_gradients(policy)
    gnorm = torch.nn.utils.clip_grad_norm_([p for p in policy.parameters() if p.requires_grad], grad_clip)
    opt.step()
    sched.step()
    terms["grad_norm"] = float(gnorm)
    return terms


def _device(device: str | None) -> str:
    if device in (None, "auto"):
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


def _to(batch: dict, device: str) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


def train_stage1(cfg, data, out, *, resume: bool = False, overwrite: bool = False, progress: bool = True,
                 device: str | None = None, init: str | Path | None = None) -> Path:
    """Train `cfg.generator.method` on a labelled episodes store; returns the checkpoint directory `out`.

    `init`: a checkpoint of the same method and model whose weights the run starts from (a fresh
    optimizer and schedule), e.g. the previous round's on an aggregated store. A run with
    model.critic_fork may start from a shared-critic checkpoint: its critic decoder starts as the shared one.
    """
    data, out, device = Path(data), Path(out), _device(device)
    started_group = dist_utils.current().world == 1
    info = dist_utils.init_distributed(device)
    if device == "cuda":
        device = f"cuda:{info.local_rank}"
    try:
        return _train(cfg, data, out, info, device, resume, overwrite, progress, init)
    finally:
        if started_group:
            dist_utils.shutdown()


def _train(cfg, data: Path, out: Path, info, device: str, resume: bool, overwrite: bool, progress: bool,
           init: str | Path | None) -> Path:
    from navcmpo.data.dataset import NavDataset
    from navcmpo.models.policy import build_policy

    if not data.exists():
        raise NavcmpoError(f"{data} does not exist; give an episodes store built by `navcmpo data build`")
    if info.main:
        prepare_out(out, resume, overwrite)
    state = check_resume(cfg, out) if resume else None
    parents = check_store(cfg, data)
    dataset = NavDataset(data, cfg, in_memory_bytes=int(cfg.stage1.memory_gb * 2**30))
    if progress and info.main and cfg.stage1.memory_gb:
        held = "held in RAM" if dataset.in_memory else f"larger than stage1.memory_gb={cfg.stage1.memory_gb:g}, read per batch"
        print(f"[train stage1] {data}: {dataset.store_bytes / 2**30:.2f} GiB of images and labels, {held}", flush=True)
    stats = dict(dataset.stats)

    if cfg.stage1.threads:
        torch.set_num_threads(cfg.stage1.threads)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    policy = build_policy(cfg, stats).to(device)
    if init is not None and state is None:
        ref, stats = _init_from(policy, cfg, Path(init))
        parents.append(ref)
    dist_utils.broadcast_module(policy)
    opt, sched = make_optimizer(policy, cfg)
    ema = EMA(policy, cfg.stage1.ema_decay) if cfg.stage1.ema_decay > 0 else None
    start = 0
    if state is not None:
        start = _restore(state, policy, opt, sched, ema, out)
    run = _Run(cfg, policy, opt, sched, ema, stats, parents, out, info, start)
    if cfg.stage1.critic_samples:
        from navcmpo.train.critic_targets import TrueScorer

        run.scorer = TrueScorer(data, dataset.labels_attrs, cfg.stage1.nogoal_explore)
    order = BatchOrder(len(dataset), cfg.stage1.batch_size, cfg.seed, info.rank, info.world, _repeats(cfg, dataset))
    loader = torch.utils.data.DataLoader(
        _SeededBatches(dataset, cfg.seed, info.rank), batch_sampler=_Batches(order, start, cfg.stage1.iters),
        num_workers=cfg.stage1.num_workers, generator=torch.Generator().manual_seed(cfg.seed + start),
        pin_memory=device.startswith("cuda"))
    run.loop(loader, device, progress)
    return out


def _repeats(cfg, dataset) -> np.ndarray | None:
    """Items near an obstacle appear stage1.near_repeat times an epoch: they are few, and they are where
    the plan errs most (benchmarks/bench_learning.py: waypoint error by obstacle distance)."""
    s1 = cfg.stage1
    if s1.near_repeat <= 1:
        return None
    return np.where(dataset.obstacle_distance < s1.near_distance, s1.near_repeat, 1)


# the weights a goal kind adds to the network (their name prefixes): new in a run that adds the kind to its --init
NEW_WEIGHTS = {"none": "goal_embed.none_token", "image": "image_goal_enc.", "pixel": "pixel_goal_enc."}


def _init_from(policy, cfg, init: Path) -> dict:
    """Load the weights of checkpoint `init` into `policy` after checking it is the same network.

    Returns (its parent ref, its normalisation stats: the weights were trained in those units).
    """
    from navcmpo.artifacts import parent_ref
    from navcmpo.models.checkpoint import load_policy, read_checkpoint_meta

    doc = read_checkpoint_meta(init)
    source, ck_cfg = load_policy(init)
    if cfg.model.critic_fork and not ck_cfg.model.critic_fork:  # a shared critic starts a forked one as its copy
        source.fork_critic()
        ck_cfg = source.cfg
    if ck_cfg.model.critic_fork and not cfg.model.critic_fork:
        raise NavcmpoError(f"--init {init} has a forked critic (its own decoder), which cannot be shared back; "
                           "set model.critic_fork=true")
    # a checkpoint may start a run that adds goal kinds: only their weights (none token, image or pixel encoder) are new
    new_kinds = set(cfg.model.goal_kinds) - set(ck_cfg.model.goal_kinds)
    same_model = ck_cfg.model.model_copy(update={"goal_kinds": cfg.model.goal_kinds}) == cfg.model \
        and set(ck_cfg.model.goal_kinds) <= set(cfg.model.goal_kinds)
    if ck_cfg.generator.method != cfg.generator.method or not same_model:
        raise NavcmpoError(f"--init {init}: a {ck_cfg.generator.method} checkpoint of another model config cannot start "
                           f"this {cfg.generator.method} run; use the same --method and --preset")
    if mismatch := observation_mismatch(ck_cfg.sim, cfg.sim):
        raise NavcmpoError(f"--init {init} reads other observations ({mismatch}): "
                           "give this run the checkpoint's sim settings (--set sim.KEY=VALUE) or train without --init")
    missing, unexpected = policy.load_state_dict(source.state_dict(), strict=False)
    new = tuple(NEW_WEIGHTS[k] for k in new_kinds)
    if unexpected or any(not k.startswith(new) for k in missing):
        raise NavcmpoError(f"--init {init}: its weights do not fit this network (missing {missing[:3]}, unexpected "
                           f"{unexpected[:3]}); use the same --method and --preset")
    return parent_ref(str(init), doc), dict(doc["stats"])


def _restore(state: dict, policy, opt, sched, ema, out: Path) -> int:
    t, meta = state["tensors"], state["meta"]
    raw = {k[len("model/"):]: v for k, v in t.items() if k.startswith("model/")}
    policy.load_state_dict(raw or checkpoint.load_weights(out))
    if ema is not None:
        ema.shadow = {k: v.to(policy.device) for k, v in checkpoint.load_weights(out).items()}
    load_optimizer_state(opt, {k: v for k, v in t.items() if k.startswith("optim/")}, meta["optimizer"])
    sched.load_state_dict(meta["scheduler"])
    set_rng_state(t, meta["rng"])
    return int(meta["iteration"])


def truncate_metrics(metrics: Path, start: int) -> None:
    """On resume keep the log up to the checkpoint, so the curve has no duplicated iterations."""
    if not metrics.exists():
        return
    keep = [ln for ln in metrics.read_text().splitlines() if ln.strip() and json.loads(ln)["iter"] <= start]
    metrics.write_text("".join(ln + "\n" for ln in keep))


class _Run:
    """The loop's state: logging, checkpointing, the NaN stop."""

    def __init__(self, cfg, policy, opt, sched, ema, stats, parents, out, info, start):
        self.cfg, self.policy, self.opt, self.sched, self.ema = cfg, policy, opt, sched, ema
        self.stats, self.parents, self.out, self.info, self.it = stats, parents, out, info, start
        self.last_saved = start if start else None
        self.scorer = None  # TrueScorer when the critic also learns generated samples
        self.metrics = checkpoint.metrics_path(out)
        if info.main:
            out.mkdir(parents=True, exist_ok=True)
            truncate_metrics(self.metrics, start)
        self.curves = Curves(out if info.main else None, start)

    def loop(self, loader, device: str, progress: bool) -> None:
        from tqdm import tqdm

        s1 = self.cfg.stage1
        bar = tqdm(total=s1.iters, initial=self.it, disable=not (progress and self.info.main), desc="stage1", unit="it")
        t_log, n_log = time.perf_counter(), 0
        for batch in loader:
            terms = train_step(self.policy, _to(batch, device), self.opt, self.sched, s1.grad_clip, self.scorer)
            self.it += 1
            if not math.isfinite(terms["loss"]):
                self._nan_stop(terms)
            if self.ema is not None:
                self.ema.update(self.policy)
            n_log += 1
            if self.it % s1.log_every == 0 or self.it == s1.iters:
                dt = time.perf_counter() - t_log
                self._log(terms, n_log * s1.batch_size * self.info.world / max(dt, 1e-9))
                t_log, n_log = time.perf_counter(), 0
            bar.set_postfix({k: f"{v:.3g}" for k, v in terms.items() if k not in ("grad_norm",)}, refresh=False)
            bar.update(1)
            if self.it % s1.ckpt_every == 0 or self.it == s1.iters:
                self.save(finished=self.it == s1.iters)
        bar.close()
        self.curves.close()

    def _log(self, terms: dict, samples_per_s: float) -> None:
        if self.info.main:
            row = {"iter": self.it, "lr": self.sched.get_last_lr()[0], "samples_per_s": samples_per_s, **terms}
            with self.metrics.open("a") as fh:
                fh.write(json.dumps(row) + "\n")
            self.curves.row(row)

    def _nan_stop(self, terms: dict) -> None:
        shown = ", ".join(f"{k}={v:.4g}" for k, v in terms.items())
        kept = f"the last good checkpoint in {self.out} is from iteration {self.last_saved}" if self.last_saved \
            else "no checkpoint was written yet"
        raise NavcmpoError(f"loss is not finite at iteration {self.it} ({shown}); training stopped, {kept}; "
                           "lower stage1.lr or check the data")

    def save(self, finished: bool) -> None:
        if self.info.main:
            tensors, meta = self._trainer_state()
            weights = self.ema.shadow if self.ema is not None else None
            checkpoint.save_checkpoint(self.out, self.policy, self.cfg, self.stats, {"tensors": tensors, "meta": meta},
                            weights=weights, iteration=self.it, parents=self.parents, finished=finished)
            self.last_saved = self.it
        dist_utils.barrier()

    def _trainer_state(self) -> tuple[dict, dict]:
        tensors, opt_meta = optimizer_state(self.opt)
        rng_t, rng_meta = rng_state()
        tensors.update(rng_t)
        if self.ema is not None:
            tensors.update({f"model/{k}": v for k, v in self.policy.state_dict().items()})
        meta = {"iteration": self.it, "optimizer": opt_meta, "scheduler": self.sched.state_dict(),
                "rng": rng_meta, "world": self.info.world}
        return tensors, meta
