"""What a `--policy` names: `expert`, `straight`, `random-turn`, a checkpoint directory or a planning server's URL.

    load_agent(spec, cfg=None, plan=None) -> (agent, checkpoint config or None)

Its own module so that the agents (eval/agents.py) and the HTTP agent (eval/http_agent.py), which builds
on them, are both below the one function that picks between them.
"""

from __future__ import annotations

from pathlib import Path

from navcmpo.errors import NavcmpoError
from navcmpo.eval.agents import REFERENCE_AGENTS, Agent, ExpertAgent, PolicyAgent, RandomTurnAgent, StraightAgent


def is_checkpoint_spec(spec: str) -> bool:
    return spec not in REFERENCE_AGENTS


def load_agent(spec: str, cfg=None, plan: dict | None = None) -> tuple[Agent, object | None]:
    """`expert`, `straight`, `random-turn`, a checkpoint directory or a server URL -> (agent, checkpoint config or None).
    A checkpoint plans with PyTorch, or with ONNX Runtime on its export where cfg.eval.runtime is onnx.

    A path that is not a checkpoint gives one line naming what is missing (from load_policy).
    """
    if spec == "expert":
        return ExpertAgent(), None
    if spec == "straight":
        return StraightAgent(), None
    if spec == "random-turn":
        return RandomTurnAgent(), None
    from navcmpo.eval.http_agent import is_http_spec, load_http_agent

    if is_http_spec(spec):
        return load_http_agent(spec, cfg, plan)
    path = Path(spec)
    if not path.exists():
        raise NavcmpoError(f"--policy {spec}: no such checkpoint directory; pass a checkpoint dir, expert, straight or random-turn")
    if not path.is_dir():
        raise NavcmpoError(f"--policy {spec}: not a directory; pass a checkpoint dir, expert, straight or random-turn")
    from navcmpo.models.checkpoint import load_policy, read_checkpoint_meta

    policy, ckpt_cfg = load_policy(path, device="cpu")
    policy.eval()
    if cfg is not None and cfg.eval.runtime != "torch":  # the same agent around ONNX Runtime sessions
        from navcmpo.export.runtime import load_onnx_planner

        import torch

        policy = load_onnx_planner(path, cfg.eval.export, threads=torch.get_num_threads(),
                                   int8=cfg.eval.runtime == "onnx-int8")
        policy.check_settings(**(plan or {}))  # before any episode: the graphs fix the plan settings
    # the checkpoint's row of the table: a Stage 2 fine-tune of navcmp reports navcmpo
    method = read_checkpoint_meta(path).get("method") or ckpt_cfg.generator.method
    odometry = cfg.eval.odometry if cfg is not None else "true"
    return PolicyAgent(policy, plan, name=str(path), method=method, odometry=odometry), ckpt_cfg
