"""A run's metrics: one JSON line per logged step in RUN/metrics.jsonl, and the same scalars in TensorBoard.
A resumed run first drops what was logged after its checkpoint, so every step appears once."""

from __future__ import annotations

import json
from pathlib import Path

from common.files import atomic_write_text

METRICS, TENSORBOARD = "metrics.jsonl", "tensorboard"


class MetricsLog:
    def __init__(self, run_dir: Path, resume_step: int = 0):
        from torch.utils.tensorboard import SummaryWriter

        self.path = Path(run_dir) / METRICS
        self._keep_until(resume_step)
        # purge_step: TensorBoard hides the events a crashed run wrote past the checkpoint it resumes from.
        self.writer = SummaryWriter(Path(run_dir) / TENSORBOARD, purge_step=resume_step + 1 if resume_step else None)
        self.file = open(self.path, "a")

    def _keep_until(self, step: int) -> None:
        """Rewrite metrics.jsonl with only the rows up to `step` (atomically; a partial last line is dropped)."""
        if not self.path.exists():
            return
        rows = []
        for line in self.path.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if row.get("step", 0) <= step:
                rows.append(line)
        atomic_write_text(self.path, "".join(f"{r}\n" for r in rows))

    def write(self, row: dict) -> None:
        self.file.write(json.dumps(row) + "\n")
        self.file.flush()
        for k, v in row.items():
            if k not in ("step", "epoch"):
                self.writer.add_scalar(k if k.startswith("val_") else f"train/{k}", v, row["step"])

    def close(self) -> None:
        self.writer.close()
        self.file.close()
