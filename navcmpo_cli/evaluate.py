"""`navcmpo eval` and `navcmpo profile`."""

from __future__ import annotations

from navcmpo_cli.common import not_yet


def eval_command() -> None:
    """Point-goal benchmark in PyBullet: SR, SPL, collisions per scene family, for a checkpoint, expert or straight."""
    not_yet("eval", 6)


def profile_command() -> None:
    """Latency of one planning step, broken down (encode, generate, CGTR, rank), for several policies in one run."""
    not_yet("profile", 6)
