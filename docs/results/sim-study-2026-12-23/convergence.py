"""Is a task converged at the study's length? Validation loss against step beside success at the
evaluated checkpoints, from a results folder of `sim.experiment --steps 8000 --eval-steps ...`.

    python docs/results/sim-study-2026-12-23/convergence.py \
        docs/results/sim-study-2026-12-23/foam_stop-8000-steps

Reads FOLDER/runs/<task>_<variant>-seed<s>/{metrics.jsonl,best.json} (the runs' logs, kept
without their checkpoints) and FOLDER/rollouts (the table's best-validation checkpoint, and
rollouts/steps/ for each --eval-steps checkpoint). Writes FOLDER/val_loss.png and prints one
markdown table: per variant, success at the best-validation checkpoint and at each evaluated step
(seeds pooled, Wilson 95 % interval), and, for a task that defines its failure causes (Foam Stop),
the failures by cause at each.
"""

from __future__ import annotations

import collections
import re
import sys
from pathlib import Path

from actjax.checkpoint import read_best
from sim import tasks as sim_tasks
from sim.report import ALL_MODES, EvalOutcomes, by_step, failure_rows, pyplot, summarize, val_losses

RUN = re.compile(r"(?P<task>.+)_(?P<variant>act(?:_o)?(?:_tau)?)-seed(?P<seed>\d+)$")


def rate(rolls: list[EvalOutcomes]) -> str:
    """Success over every hidden mode, seeds pooled: "rate [lo, hi] (n)"."""
    return next(r.cell() for r in summarize(rolls) if r.mode == ALL_MODES and r.metric == "success")


def causes(rolls: list[EvalOutcomes]) -> str:
    """The failures by cause, all modes together: "cause n, ..." (only causes that occur)."""
    task = sim_tasks.make(rolls[0].task)
    total = collections.Counter()
    for row in failure_rows(rolls, {task.name: task.failure_causes}):
        total.update(row.causes)
    return ", ".join(f"{c} {k}" for c, k in total.items() if k)


def main(folder: Path) -> None:
    runs = sorted(p for p in (folder / "runs").iterdir() if RUN.match(p.name))
    losses = {run: val_losses(run) for run in runs}
    best_step = {run: read_best(run)["step"] for run in runs}
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    for i, run in enumerate(runs):
        ax.plot(list(losses[run]), list(losses[run].values()), label=run.name, color=f"C{i}")
        ax.plot([best_step[run]], [losses[run][best_step[run]]], "o", color=f"C{i}")
    ax.set(xlabel="training step", ylabel="validation loss (L1 + KL weight × KL)",
           title=f"{folder.name}: validation loss (dot: best-validation checkpoint)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(folder / "val_loss.png", dpi=120)
    plt.close(fig)

    table = [EvalOutcomes.load(p) for p in sorted((folder / "rollouts").glob("*.npz"))]
    steps = by_step(EvalOutcomes.load(p) for p in sorted((folder / "rollouts" / "steps").glob("*.npz")))
    variants = list(dict.fromkeys(r.variant for r in table))

    def of(v, rolls):
        return [r for r in rolls if r.variant == v]

    head = ["variant", "best validation (step per seed)"] + [f"step {s}" for s, _ in steps]
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for v in variants:
        best = " / ".join(str(best_step[run]) for run in runs if RUN.match(run.name)["variant"] == v)
        cells = [f"{rate(of(v, table))} (steps {best})"] + [rate(of(v, rolls)) for _, rolls in steps]
        print(f"| {v} | " + " | ".join(cells) + " |")
    lines = []
    for v in variants:
        per = [causes(of(v, table))] + [causes(of(v, rolls)) for _, rolls in steps]
        if any(per):  # a task without failure causes (or rollouts without final metrics): none
            lines.append(f"- {v}: best validation: {per[0]}; "
                         + "; ".join(f"step {s}: {c}" for (s, _), c in zip(steps, per[1:], strict=True)))
    if lines:
        print("\nFailures by cause (all modes):\n\n" + "\n".join(lines))
    print(f"\nwrote {folder / 'val_loss.png'}; val loss per run at its best step and at the last: "
          + "; ".join(f"{run.name} {min(losses[run].values()):.3f} / {losses[run][max(losses[run])]:.3f}"
                      for run in runs))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
