"""Training metrics: JSONL always, TensorBoard when installed, Weights & Biases only when asked; loss-curve plots."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any

from ..io import write_text_atomic

METRICS_FILE = "metrics.jsonl"
LOSS_KEYS = ("g2r", "r2g", "action")


class MetricsLogger:
    def __init__(
        self, run_dir: str | Path, wandb_project: str | None = None, config: dict | None = None, resume_step: int = 0
    ) -> None:
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / METRICS_FILE
        kept = []  # a fresh run starts the file afresh (a killed earlier attempt's records are not this run's)
        if resume_step and self.path.exists():  # drop records past the checkpoint we resume from
            kept = [record for record in _records(self.path) if record["step"] <= resume_step]
        write_text_atomic(self.path, "".join(json.dumps(record) + "\n" for record in kept))
        self.file = open(self.path, "a")  # noqa: SIM115 (kept open for the run)
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tensorboard = SummaryWriter(str(self.run_dir / "tensorboard"))
        except ImportError:
            self.tensorboard = None
        self.wandb = None
        if wandb_project:
            import wandb  # optional: only imported when asked for

            self.wandb = wandb.init(project=wandb_project, dir=str(self.run_dir), config=config, resume="allow")

    def log(self, step: int, values: dict[str, Any]) -> None:
        record = {"step": step, **values}
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        if self.tensorboard is not None:
            for key, value in values.items():
                if isinstance(value, (int, float)):
                    self.tensorboard.add_scalar(key, value, step)
        if self.wandb is not None:
            self.wandb.log(values, step=step)

    def close(self) -> None:
        self.file.close()
        if self.tensorboard is not None:
            self.tensorboard.close()
        if self.wandb is not None:
            self.wandb.finish()


def read_metrics(run_dir: str | Path) -> list[dict[str, Any]]:
    path = Path(run_dir) / METRICS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: is {run_dir} a training run directory?")
    return _records(path)


def _records(path: Path) -> list[dict[str, Any]]:
    """The file's records; a last line torn by a kill while it was appended is left out."""
    lines = path.read_text().split("\n")
    records = [json.loads(line) for line in lines[:-1] if line.strip()]
    if lines[-1].strip():  # no newline after it: it was being written
        with contextlib.suppress(ValueError):
            records.append(json.loads(lines[-1]))
    return records


def plot_run(run_dir: str | Path, output: str | Path | None = None, smooth: int = 20) -> Path:
    """Loss curves (raw and moving average) of a run, one panel per loss, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    records = [r for r in read_metrics(run_dir) if "loss/total" in r]
    if not records:
        raise ValueError(f"{run_dir}: no loss records to plot yet")
    steps = np.array([r["step"] for r in records])
    # A variant logs the losses it does not train as 0 (action-only: G2R and R2G); those get no panel.
    keys = [k for k in ("total", *LOSS_KEYS) if f"loss/{k}" in records[0] and any(r[f"loss/{k}"] != 0 for r in records)]
    figure, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3.2), squeeze=False)
    for axis, key in zip(axes[0], keys, strict=True):
        values = np.array([r[f"loss/{key}"] for r in records], dtype=float)
        window = max(1, min(smooth, len(values) // 5))  # short runs get a shorter moving average
        axis.plot(steps, values, alpha=0.35 if window > 1 else 1.0, linewidth=0.9, label="logged")
        if window > 1:
            kernel = np.ones(window) / window
            axis.plot(steps[window - 1 :], np.convolve(values, kernel, mode="valid"), label=f"mean of {window}")
        axis.set_title(
            {
                "total": "total",
                "g2r": "G2R (SmoothL1)",
                "r2g": "R2G (flow matching)",
                "action": "action (flow matching)",
            }[key]
        )
        axis.set_xlabel("step")
        axis.set_yscale("log")
        axis.grid(alpha=0.3)
    axes[0][0].legend()
    figure.suptitle(Path(run_dir).name)
    figure.tight_layout()
    output = Path(output) if output else Path(run_dir) / "plots" / "losses.png"
    output.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(output, dpi=110)
    plt.close(figure)
    return output
