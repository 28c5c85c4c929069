"""`navcmpo quickstart`: the whole chain on one preset."""

from __future__ import annotations

from navcmpo_cli.common import not_yet


def quickstart_command() -> None:
    """Build data, label it, train navcmp, evaluate it against expert and straight, all on the default preset."""
    not_yet("quickstart", 2)
