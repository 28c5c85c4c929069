"""Trajectory generators behind one interface (STYLE.md).

    gen.loss(x0, cond) -> (loss, {term: float})
    gen.sample(cond, steps, return_chain=False, ...) -> z0 (B, W, C) [, Chain]
    gen.log_prob(cond, chain, sigma) -> (B, n) log-density of each stochastic step of a stored chain

A generator holds no parameters: it calls the policy's velocity network
`net(z, times, cond) -> (out, features)` and differs only in what `out` means
and how the chain is integrated. The policy and trainers never ask which one
they hold. x0 and z are trajectories in the policy's representation (B, W, C),
navcmpo.models.trajectory.

- MeanFlow (navcmp; MP1 adds the dispersive loss and samples in 1 step):
  z_t = (1-t) x + t eps, v = eps - x, net predicts the average velocity
  u(z, r, t) from times (t, t - r); target v - (t - r) sg(du/dt) with du/dt
  from `torch.func.jvp` on (z, r, t), tangents (v, 0, 1); only the decoder is
  under the JVP (the condition is computed once, outside).
- DDPM (navdp): epsilon prediction, squaredcos_cap_v2 betas, clip_sample.
- Rectified flow matching (flownav): net predicts v, Euler steps from t=1 to 0.

Stage 2 (DPPO's `forward(cond, return_chain=True)` / `get_logprobs(cond, chain)`
split): with `sigma > 0` the last `stochastic` steps of a deterministic chain
are Gaussian, z_{k+1} = mu_k(z_k) + sigma * clip(xi, +-noise_clip), and
`log_prob` scores a stored `Chain` under the current weights. Shapes: B batch,
W waypoints, T steps, n stochastic steps.
"""

from __future__ import annotations

import abc
import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from navcmpo.errors import NavcmpoError
from navcmpo.models.layers import jvp_safe

LOG_2PI = math.log(2 * math.pi)


def cuda_sync(device: torch.device | str) -> None:
    """Wait for the GPU's queued work (a no-op on the CPU), so wall times count it where it happens."""
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@dataclass
class Chain:
    """The states of steps [start, start + n) of a `steps`-step chain, as sampled.

    states (n+1, B, W, C): states[0] enters step `start`, states[j+1] is the output of step start+j.
    guided (B, W, C) or None: the state the last step read after the guide (CGTR), held constant.
    """

    states: torch.Tensor
    guided: torch.Tensor | None
    start: int
    steps: int

    def step_input(self, j: int) -> torch.Tensor:
        """The state step start+j read: the guided state for the chain's last step, else states[j]."""
        last = self.start + j == self.steps - 1
        return self.guided if last and self.guided is not None else self.states[j]

    def select(self, idx) -> "Chain":
        """The chains of batch rows `idx`."""
        return Chain(self.states[:, idx], None if self.guided is None else self.guided[idx], self.start, self.steps)


def gaussian_log_prob(x: torch.Tensor, mean: torch.Tensor, sigma: float, clamp=(-5.0, 2.0),
                      waypoints: int | None = None) -> torch.Tensor:
    """Log N(x; mean, sigma^2 I) per dimension, clamped (DPPO), summed over the first `waypoints`
    waypoints' dimensions (all where None): (B, W, C) -> (B,)."""
    lp = -0.5 * ((x - mean) / sigma).pow(2) - math.log(sigma) - 0.5 * LOG_2PI
    return lp[:, :waypoints].clamp(*clamp).flatten(1).sum(1)


class Generator(abc.ABC):
    """The interface every generator implements; `IterativeGenerator` is the shared chain sampler."""

    n_times = 1
    fine_tunable = False  # Stage 2 fine-tunes the chain of this generator (a MeanFlow chain)

    def __init__(self, net: Callable, gcfg, waypoints: int, channels: int = 3):
        self.net, self.cfg, self.waypoints, self.channels = net, gcfg, waypoints, channels

    @abc.abstractmethod
    def loss(self, x0: torch.Tensor, cond) -> tuple[torch.Tensor, dict]:
        """The Stage 1 generator loss on normalised trajectories x0 (B, W, C)."""

    @abc.abstractmethod
    def sample(self, cond, steps: int, return_chain: bool = False, **kwargs):
        """z0 (B, W, C) from noise in `steps` steps; with return_chain also the `Chain`."""

    @abc.abstractmethod
    def log_prob(self, cond, chain: Chain, sigma: float, clamp=(-5.0, 2.0), waypoints: int | None = None,
                 means: list | None = None) -> torch.Tensor:
        """(B, n) log-density of each step of `chain` under the current network, over the first `waypoints`."""


class IterativeGenerator(Generator):
    """A chain of `step` updates from t=1 to t=0; optionally Gaussian around the update (Stage 2)."""

    @abc.abstractmethod
    def step(self, z: torch.Tensor, k: int, steps: int, cond, generator=None) -> torch.Tensor:
        """One update of the chain, defined by each subclass."""

    def sample(self, cond, steps: int, return_chain: bool = False, noise: torch.Tensor | None = None,
               guide: Callable | None = None, generator: torch.Generator | None = None,
               step_times: list | None = None, sigma: float = 0.0, stochastic: int = 0,
               noise_clip: float = 3.0, start: int = 0, stop: int | None = None,
               step_noise: torch.Tensor | None = None):
        """Integrate steps [start, stop) of a `steps`-step chain from t=1 (noise) to t=0 (data).

        `noise` is the state entering step `start` (drawn N(0, I) when None).
        `guide(z) -> z` is applied once, to the state entering the last step
        (the output of the penultimate step; for steps=1 the noise itself).
        With sigma > 0 the last `stochastic` steps add sigma * clip(xi, +-noise_clip), xi ~ N(0, I), or xi =
        step_noise[j] for the j-th of them where `step_noise` (stochastic, B, W, C) is given.
        `step_times` (a list) receives the wall time of each step in ms.
        """
        stop = steps if stop is None else stop
        B = cond.memory.shape[0]
        z = noise if noise is not None else torch.randn(B, self.waypoints, self.channels, device=cond.memory.device, generator=generator)
        states, guided = [z], None
        for k in range(start, stop):
            if guide is not None and k == steps - 1:
                z = guided = guide(z)
            t0 = time.perf_counter()
            z = self.step(z, k, steps, cond, generator)
            if sigma > 0 and k >= steps - stochastic:
                j = k - (steps - stochastic)
                xi = step_noise[j] if step_noise is not None else torch.randn(z.shape, device=z.device,
                                                                              generator=generator)
                z = z + sigma * xi.clamp(-noise_clip, noise_clip)
            if step_times is not None:
                cuda_sync(z.device)
                step_times.append(1000.0 * (time.perf_counter() - t0))
            states.append(z)
        return (z, Chain(torch.stack(states), guided, start, steps)) if return_chain else z

    def step_means(self, cond, chain: Chain) -> list[torch.Tensor]:
        """The mean (B, W, C) of each stored step of `chain` under the current network: step(input_j)."""
        return [self.step(chain.step_input(j), chain.start + j, chain.steps, cond) for j in range(len(chain.states) - 1)]

    def log_prob(self, cond, chain: Chain, sigma: float, clamp=(-5.0, 2.0), waypoints: int | None = None,
                 means: list | None = None) -> torch.Tensor:
        """(B, n): log N(states[j+1]; step(input_j), sigma^2), summed over the first `waypoints` waypoints'
        dimensions (the executed prefix; DPPO scores only the executed action). `means`: step_means already
        computed for this chain and cond."""
        if len(chain.states) == 1:  # no stochastic step (K_ft = 0)
            return chain.states.new_zeros(chain.states.shape[1], 0)
        means = self.step_means(cond, chain) if means is None else means
        out = [gaussian_log_prob(chain.states[j + 1], mu, sigma, clamp, waypoints) for j, mu in enumerate(means)]
        return torch.stack(out, dim=1)


def _logit_normal(n: int, mu: float, sigma: float, device) -> torch.Tensor:
    return torch.sigmoid(torch.randn(n, device=device) * sigma + mu)


class MeanFlow(IterativeGenerator):
    n_times = 2  # embeddings of t and t - r
    fine_tunable = True

    def __init__(self, net, gcfg, waypoints: int, channels: int = 3):
        super().__init__(net, gcfg, waypoints, channels)
        self.dispersive = gcfg.spec.dispersive

    def _u(self, z, r, t, cond):
        return self.net(z, torch.stack([t, t - r], dim=1), cond)

    def sample_times(self, n: int, device) -> tuple[torch.Tensor, torch.Tensor]:
        """(t, r) (n,) each: logit-normal pair, t = max, r = min; a fraction flow_ratio has r = t."""
        a = _logit_normal(n, self.cfg.t_mu, self.cfg.t_sigma, device)
        b = _logit_normal(n, self.cfg.t_mu, self.cfg.t_sigma, device)
        t, r = torch.maximum(a, b), torch.minimum(a, b)
        same = torch.rand(n, device=device) < self.cfg.mean_flow_ratio
        return t, torch.where(same, t, r)

    def target(self, z, r, t, v, cond):
        """u (B, W, C), sg(u_tgt), features: one JVP through the decoder only."""
        def fn(z_, r_, t_):
            return self._u(z_, r_, t_, cond)

        with jvp_safe():
            u, dudt, feats = torch.func.jvp(fn, (z, r, t), (v, torch.zeros_like(r), torch.ones_like(t)), has_aux=True)
        u_tgt = v - (t - r).clamp(0.0, 1.0)[:, None, None] * dudt
        return u, u_tgt.detach(), feats

    def loss(self, x0: torch.Tensor, cond) -> tuple[torch.Tensor, dict]:
        B = x0.shape[0]
        eps = torch.randn_like(x0)
        t, r = self.sample_times(B, x0.device)
        z = (1 - t)[:, None, None] * x0 + t[:, None, None] * eps
        u, u_tgt, feats = self.target(z, r, t, eps - x0, cond)
        # (B,) mean of squares per sample. MeanFlow's code sums over dimensions; the adaptive weight
        # makes the loss scale-free either way, but the sum would shrink this term's gradient 72-fold
        # next to the OPP / critic / aux losses that share the network.
        err = (u - u_tgt).pow(2).flatten(1).mean(1)
        weight = 1.0 / (err.detach() + self.cfg.adaptive_c).pow(self.cfg.adaptive_p)
        loss = (weight * err).mean()
        terms = {"gen_mse": err.detach().mean().item()}
        same = r == t  # there u_tgt = v, a fixed target: the steadier learning curve of the two
        if bool(same.any()):
            terms["v_mse"] = err.detach()[same].mean().item()
        if self.dispersive:
            disp = dispersive_loss(feats, self.cfg.dispersive_tau)
            loss = loss + self.cfg.dispersive_weight * disp
            terms["dispersive"] = disp.item()
        return loss, terms

    def step(self, z, k, steps, cond, generator=None):
        t = torch.full((z.shape[0],), 1.0 - k / steps, device=z.device)
        r = torch.full_like(t, 1.0 - (k + 1) / steps)
        u, _ = self._u(z, r, t, cond)
        return z - (t - r)[:, None, None] * u


def dispersive_loss(feats: torch.Tensor, tau: float = 1.0) -> torch.Tensor:
    """MP1: log mean_ij exp(-D_ij / tau), D = squared distances of features (B, D) normalised by their max."""
    d = torch.cdist(feats, feats).pow(2)
    d = d / (d.detach().max() + 1e-8)
    return torch.logsumexp(-d.flatten() / tau, dim=0) - math.log(d.numel())


class FlowMatching(IterativeGenerator):
    """Rectified flow: net predicts v = eps - x at time t ~ U(0, 1); Euler from t=1 to 0."""

    def loss(self, x0, cond):
        eps = torch.randn_like(x0)
        t = torch.rand(x0.shape[0], device=x0.device)
        z = (1 - t)[:, None, None] * x0 + t[:, None, None] * eps
        v, _ = self.net(z, t[:, None], cond)
        mse = (v - (eps - x0)).pow(2).mean()
        return mse, {"gen_mse": mse.item()}

    def step(self, z, k, steps, cond, generator=None):
        t = torch.full((z.shape[0],), 1.0 - k / steps, device=z.device)
        v, _ = self.net(z, t[:, None], cond)
        return z - v / steps


def squaredcos_cap_v2(n: int, max_beta: float = 0.999) -> np.ndarray:
    """Betas from alpha_bar(s) = cos^2(((s + 0.008) / 1.008) pi / 2) (Nichol & Dhariwal), (n,)."""
    ab = lambda s: math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    return np.array([min(1 - ab((i + 1) / n) / ab(i / n), max_beta) for i in range(n)])


class DDPM(IterativeGenerator):
    """NavDP's DDPM: epsilon prediction over ddpm_train_steps, ancestral sampling with clip_sample."""

    def __init__(self, net, gcfg, waypoints: int, channels: int = 3):
        super().__init__(net, gcfg, waypoints, channels)
        self.n_train = gcfg.ddpm_train_steps
        self.alpha_bar = torch.tensor(np.cumprod(1 - squaredcos_cap_v2(self.n_train)), dtype=torch.float32)

    def _time(self, k: torch.Tensor) -> torch.Tensor:
        return (k.float() / self.n_train)[:, None]

    def loss(self, x0, cond):
        k = torch.randint(0, self.n_train, (x0.shape[0],), device=x0.device)
        ab = self.alpha_bar.to(x0.device)[k][:, None, None]
        eps = torch.randn_like(x0)
        eps_pred, _ = self.net(ab.sqrt() * x0 + (1 - ab).sqrt() * eps, self._time(k), cond)
        mse = (eps_pred - eps).pow(2).mean()
        return mse, {"gen_mse": mse.item()}

    def sample(self, cond, steps: int, **kwargs):
        if steps > self.n_train:
            raise NavcmpoError(f"DDPM samples at most generator.ddpm_train_steps = {self.n_train} steps, "
                               f"asked for {steps}; pass --steps {self.n_train} or fewer")
        return super().sample(cond, steps, **kwargs)

    def log_prob(self, cond, chain, sigma, clamp=(-5.0, 2.0), waypoints=None, means=None):
        # its steps draw their own noise: a fixed-sigma Gaussian around `step` is not its chain's density
        raise NavcmpoError("the DDPM chain (navdp) has no likelihood here; Stage 2 fine-tunes MeanFlow chains (navcmp, mp1)")

    def timesteps(self, steps: int) -> list[int]:
        """Descending train timesteps used by `steps` sampling steps (all of them when steps = n_train)."""
        steps = min(steps, self.n_train)
        return [int(round(x)) for x in np.linspace(self.n_train - 1, 0, steps)]

    def step(self, z, k, steps, cond, generator=None):
        ts = self.timesteps(steps)
        t, prev = ts[k], (ts[k + 1] if k + 1 < len(ts) else -1)
        ab_t = float(self.alpha_bar[t])
        ab_prev = float(self.alpha_bar[prev]) if prev >= 0 else 1.0
        beta = 1 - ab_t / ab_prev
        eps, _ = self.net(z, self._time(torch.full((z.shape[0],), t, device=z.device)), cond)
        x0 = ((z - math.sqrt(1 - ab_t) * eps) / math.sqrt(ab_t)).clamp(-self.cfg.ddpm_clip, self.cfg.ddpm_clip)
        mean = (math.sqrt(ab_prev) * beta / (1 - ab_t)) * x0 + (math.sqrt(1 - beta) * (1 - ab_prev) / (1 - ab_t)) * z
        if prev < 0:
            return mean
        var = (1 - ab_prev) / (1 - ab_t) * beta
        noise = torch.randn(z.shape, device=z.device, generator=generator)
        return mean + math.sqrt(max(var, 1e-20)) * noise


GENERATORS = {"meanflow": MeanFlow, "flow_matching": FlowMatching, "ddpm": DDPM}  # Method.generator -> class


def make_generator(gcfg, net: Callable, waypoints: int, channels: int = 3) -> Generator:
    """The generator of `gcfg.method`, from its row of the method table (navcmpo.methods)."""
    return GENERATORS[gcfg.spec.generator](net, gcfg, waypoints, channels)
