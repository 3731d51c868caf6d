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

import json
import re
import sys
from pathlib import Path

from sim import tasks as sim_tasks
from sim.report import EvalOutcomes, failure_rows, pyplot, wilson_interval

RUN = re.compile(r"(?P<task>.+)_(?P<variant>act(?:_o)?(?:_tau)?)-seed(?P<seed>\d+)$")
STEP = re.compile(r"-step(?P<step>\d+)\.npz$")


def val_losses(run: Path) -> tuple[list[int], list[float]]:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    val = [(r["step"], r["loss"]) for r in rows if r.get("split") == "val"]
    return [s for s, _ in val], [v for _, v in val]


def rate(rolls: list[EvalOutcomes]) -> str:
    ok = sum(int(r.success["success"].sum()) for r in rolls)
    n = sum(r.n for r in rolls)
    lo, hi = wilson_interval(ok, n)
    return f"{ok / n:.0%} [{lo:.0%}, {hi:.0%}] ({n})"


def causes(rolls: list[EvalOutcomes]) -> str:
    """The failures by cause, all modes together: "cause n, ..." (only causes that occur)."""
    task = sim_tasks.make(rolls[0].task)
    rows = failure_rows(rolls, {task.name: task.failure_causes})
    if not rows:
        return ""
    total: dict[str, int] = {}
    for row in rows:
        for cause, k in row.causes.items():
            total[cause] = total.get(cause, 0) + k
    return ", ".join(f"{c} {k}" for c, k in total.items() if k)


def main(folder: Path) -> None:
    runs = sorted(p for p in (folder / "runs").iterdir() if RUN.match(p.name))
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    for i, run in enumerate(runs):
        steps, loss = val_losses(run)
        best = json.loads((run / "best.json").read_text())["step"]
        line, = ax.plot(steps, loss, label=run.name, color=f"C{i}")
        ax.plot([best], [loss[steps.index(best)]], "o", color=line.get_color())
    ax.set(xlabel="training step", ylabel="validation loss (L1 + KL weight × KL)",
           title=f"{folder.name}: validation loss (dot: best-validation checkpoint)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(folder / "val_loss.png", dpi=120)
    plt.close(fig)

    table = {p: EvalOutcomes.load(p) for p in sorted((folder / "rollouts").glob("*.npz"))}
    at_step = {p: EvalOutcomes.load(p) for p in sorted((folder / "rollouts" / "steps").glob("*.npz"))}
    steps = sorted({int(STEP.search(p.name)["step"]) for p in at_step})
    variants = list(dict.fromkeys(r.variant for r in table.values()))
    best_steps = {RUN.match(r.name)["variant"]: [] for r in runs}
    for run in runs:
        best_steps[RUN.match(run.name)["variant"]].append(
            json.loads((run / "best.json").read_text())["step"])
    head = ["variant", "best validation (step per seed)"] + [f"step {s}" for s in steps]
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for v in variants:
        best = [r for r in table.values() if r.variant == v]
        cells = [f"{rate(best)} (steps {' / '.join(map(str, best_steps[v]))})"]
        cells += [rate([r for p, r in at_step.items() if r.variant == v and f"-step{s}." in p.name])
                  for s in steps]
        print(f"| {v} | " + " | ".join(cells) + " |")
    lines = []
    for v in variants:
        per = [causes([r for r in table.values() if r.variant == v])]
        per += [causes([r for p, r in at_step.items() if r.variant == v and f"-step{s}." in p.name])
                for s in steps]
        if any(per):  # a task without failure causes (or rollouts without final metrics): none
            lines.append(f"- {v}: best validation: {per[0]}; "
                         + "; ".join(f"step {s}: {c}" for s, c in zip(steps, per[1:], strict=True)))
    if lines:
        print("\nFailures by cause (all modes):\n\n" + "\n".join(lines))
    print(f"\nwrote {folder / 'val_loss.png'}; val loss per run at its best step and at the last: "
          + "; ".join(f"{run.name} {min(val_losses(run)[1]):.3f} / {val_losses(run)[1][-1]:.3f}"
                      for run in runs))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
