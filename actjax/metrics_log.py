"""Training metrics: one JSON object per line in metrics.jsonl, and a loss-curve PNG."""

from __future__ import annotations

import json
from pathlib import Path

METRICS_FILE = "metrics.jsonl"
PLOT_FILE = "loss.png"


class MetricsLog:
    def __init__(self, run_dir: Path, enabled: bool = True):
        self.path = Path(run_dir) / METRICS_FILE
        self.enabled = enabled

    def truncate_after(self, step: int) -> None:
        """Drop records past `step` (written by a killed run after its last checkpoint)."""
        if not self.enabled or not self.path.exists():
            return
        keep = [line for line in self.path.read_text().splitlines()
                if line.strip() and json.loads(line)["step"] <= step]
        self.path.write_text("".join(line + "\n" for line in keep))

    def write(self, record: dict) -> None:
        if not self.enabled:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")

    def read(self) -> list[dict]:
        if not self.path.exists():
            return []
        return [json.loads(line) for line in self.path.read_text().splitlines() if line.strip()]

    def plot(self) -> Path | None:
        if not self.enabled:
            return None
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        records = self.read()
        train = [r for r in records if r.get("split") == "train"]
        val = [r for r in records if r.get("split") == "val"]
        if not train:
            return None
        fig, ax = plt.subplots(figsize=(7, 4))
        ax.plot([r["step"] for r in train], [r["loss"] for r in train], label="train loss")
        if "kl" in train[0]:
            ax.plot([r["step"] for r in train], [r["kl"] for r in train], label="train KL", alpha=0.6)
        if val:
            ax.plot([r["step"] for r in val], [r["loss"] for r in val], "o-", label="val loss")
        ax.set_yscale("log")
        ax.set_xlabel("step")
        ax.set_ylabel("loss (normalised units)")
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        out = self.path.parent / PLOT_FILE
        fig.savefig(out, dpi=100)
        plt.close(fig)
        return out
