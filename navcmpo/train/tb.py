"""TensorBoard curves of a training run, beside its metrics.jsonl (the optional `tensorboard` extra).

    curves = Curves(out_dir, start)   # start: the iteration a resumed run continues from (0 = fresh)
    curves.row(row)                   # each metrics.jsonl row: every number under its own key, step row["iter"]
    curves.close()

Without tensorboard installed (or off the main rank: Curves(None, ...)) every call does nothing, so
training runs as without it. `tensorboard --logdir runs/` shows each checkpoint directory as a run.
"""

from __future__ import annotations

import math
from pathlib import Path


def available() -> bool:
    try:
        from torch.utils.tensorboard import SummaryWriter  # noqa: F401  (ImportError without tensorboard)
    except ImportError:
        return False
    return True


class Curves:
    def __init__(self, directory: str | Path | None, start: int = 0):
        self.directory = None if directory is None or not available() else Path(directory)
        self.start = start
        self._writer = None

    def row(self, row: dict) -> None:
        if self.directory is None:
            return
        if self._writer is None:  # opened at the first row: a run that fails before logging leaves no event file
            from torch.utils.tensorboard import SummaryWriter

            # a resumed run hides the events logged after its checkpoint (steps > start), as truncate_metrics
            # drops those rows; purge_step P hides steps >= P
            self._writer = SummaryWriter(str(self.directory), purge_step=self.start + 1 if self.start else None)
        step = int(row["iter"])
        for key, value in row.items():
            if key != "iter" and isinstance(value, (int, float)) and math.isfinite(value):
                self._writer.add_scalar(key, float(value), step)
        self._writer.flush()  # a curve to watch while it runs, and a killed run keeps its rows

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
