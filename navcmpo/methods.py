"""The methods of the paper's table as data: what differs between them is one row of `METHODS`.

    METHODS[name] -> Method(generator, steps, flow_ratio, dispersive, opp, cgtr)
    resolve_plan(cfg, steps=None, candidates=None, cgtr=None, eta=None, delta=None, ...) -> dict (range-checked)

Config (`generator.method`, its defaults), the policy (OPP, planning), eval and
profile read these rows; none of them branches on a method's name. A new
method is a new row (and, for a new kind of generator, a class in
`navcmpo.models.generators.GENERATORS`). Stage 2 (`navcmpo`, navcmp + PPO) is
not implemented, so it has no row yet.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Method:
    generator: str  # navcmpo.models.generators.GENERATORS key
    steps: int  # default sampling steps
    flow_ratio: float | None  # MeanFlow: fraction of the batch with r = t; None where there is no MeanFlow
    dispersive: bool  # MP1's dispersive loss on the decoder features
    opp: bool  # OPP loss in stage 1 by default
    cgtr: bool  # critic-guided refinement when planning by default


METHODS = {
    "navcmp": Method("meanflow", steps=5, flow_ratio=0.75, dispersive=False, opp=True, cgtr=True),
    "navdp": Method("ddpm", steps=10, flow_ratio=None, dispersive=False, opp=False, cgtr=False),
    "flownav": Method("flow_matching", steps=5, flow_ratio=None, dispersive=False, opp=False, cgtr=False),
    "mp1": Method("meanflow", steps=1, flow_ratio=0.5, dispersive=True, opp=False, cgtr=False),
}


PLAN_SETTINGS = ("steps", "candidates", "cgtr", "eta", "delta", "fallback", "hold_turn", "guard", "guard_margin",
                 "nogoal_guard_margin")  # resolve_plan's keys


def resolve_plan(cfg, steps=None, candidates=None, cgtr=None, eta=None, delta=None, fallback=None,
                 hold_turn=None, guard=None, guard_margin=None, nogoal_guard_margin=None) -> dict:
    """steps, candidates, cgtr, eta, delta, fallback, hold_turn, guard, guard_margin, nogoal_guard_margin a policy of
    config `cfg` plans with: each given value (None = not given), else cfg.plan's, else the method's default
    (fallback None = off). The command line's --guard-margin gives both margins.

    The one place plan settings are resolved, so the one place they are range-checked: eval, serve, profile,
    aggregate and Stage 2 refuse steps or candidates below 1, a negative or non-finite eta, delta <= 0 and a
    non-finite fallback and a negative guard margin alike (NavcmpoError, one line)."""
    pc = cfg.plan
    if cgtr is None:
        cgtr = pc.cgtr if pc.cgtr is not None else METHODS[cfg.generator.method].cgtr
    fallback = pc.fallback if fallback is None else fallback
    return {"steps": _whole(cfg.generator.sample_steps if steps is None else steps, "steps"),
           "candidates": _whole(pc.candidates if candidates is None else candidates, "candidates"),
           "cgtr": bool(cgtr), "eta": _real(pc.eta if eta is None else eta, "eta", 0.0, True),
           "delta": _real(pc.delta if delta is None else delta, "delta", 0.0, False),
           "fallback": None if fallback is None else _real(fallback, "fallback"),
           "hold_turn": bool(pc.hold_turn if hold_turn is None else hold_turn),
           "guard": bool(pc.guard if guard is None else guard),
           "guard_margin": _real(pc.guard_margin if guard_margin is None else guard_margin, "guard-margin", 0.0, True),
           "nogoal_guard_margin": _real(pc.nogoal_guard_margin if nogoal_guard_margin is None else nogoal_guard_margin,
                                        "guard-margin", 0.0, True)}


def _whole(value, name: str) -> int:
    from navcmpo.errors import NavcmpoError

    if isinstance(value, bool) or not float(value).is_integer() or value < 1:
        raise NavcmpoError(f"--{name} {value}: must be a whole number of at least 1")
    return int(value)


def _real(value, name: str, low: float | None = None, inclusive: bool = True) -> float:
    import math

    from navcmpo.errors import NavcmpoError

    x = float(value)
    if not math.isfinite(x):
        raise NavcmpoError(f"--{name} {value}: must be a finite number")
    if low is not None and (x < low or (x == low and not inclusive)):
        raise NavcmpoError(f"--{name} {value}: must be {'at least' if inclusive else 'above'} {low:g}")
    return x
