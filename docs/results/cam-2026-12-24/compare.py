"""The table, the paired tests and the figure of this folder, from the evaluations kept in it.

    python docs/results/cam-2026-12-24/compare.py

Each subfolder holds one policy's sim.eval output on the same 100 worlds (`--seed 0`); its
rollouts-*.npz (sim.report.EvalOutcomes: per-episode success and hidden mode, in the same episode
order for every policy, which is what makes the paired test valid) gives both the rates (Wilson
95 % intervals, sim.report.summarize) and the paired test:
exact McNemar, a two-sided binomial test on the discordant episodes (scipy.stats.binomtest; scipy
comes with jax). Writes success.png and prints the Markdown tables README.md quotes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.stats import binomtest

from sim.report import EvalOutcomes, Row, pyplot, summarize

HERE = Path(__file__).resolve().parent
MODES = ("all", "soft", "stiff")
# (folder, label): 50 then 200 demonstrations; the camera policy beside its two state-only controls.
POLICIES = (
    ("cam_frozen_bn_50", "camera, frozen BN, 50 demos"),
    ("blind_50", "blind, 50 demos"),
    ("env_state_50", "env_state, 50 demos"),
    ("cam_group_norm_50", "camera, GroupNorm, 50 demos"),
    ("cam_group_norm_50_seed1", "camera, GroupNorm, 50 demos, seed 1"),
    ("cam_group_norm_200", "camera, GroupNorm, 200 demos"),
    ("blind_200", "blind, 200 demos"),
    ("env_state_200", "env_state, 200 demos"),
)
PAIRS = (
    ("cam_group_norm_50", "cam_frozen_bn_50"),
    ("cam_group_norm_50", "blind_50"),
    ("cam_group_norm_50", "env_state_50"),
    ("cam_group_norm_50_seed1", "cam_group_norm_50"),
    ("cam_group_norm_50_seed1", "blind_50"),
    ("cam_frozen_bn_50", "blind_50"),
    ("cam_group_norm_200", "cam_group_norm_50"),
    ("cam_group_norm_200", "blind_200"),
    ("cam_group_norm_200", "env_state_200"),
)


def outcomes(folder: str) -> EvalOutcomes:
    (path,) = (HERE / folder).glob("rollouts-*.npz")
    return EvalOutcomes.load(path)


def rows(result: EvalOutcomes) -> dict[str, Row]:
    """mode -> the success metric's row."""
    return {r.mode: r for r in summarize([result]) if r.metric == "success"}


def paired(a: EvalOutcomes, b: EvalOutcomes) -> list[str]:
    sa, sb, ma = a.success["success"], b.success["success"], a.modes
    if not (ma == b.modes).all():
        raise ValueError(f"{a.extra['checkpoint']} and {b.extra['checkpoint']} were not evaluated on the same worlds")
    out = []
    for mode in MODES:
        m = np.ones_like(sa) if mode == "all" else ma == mode
        won, lost = int((sa & ~sb & m).sum()), int((~sa & sb & m).sum())
        p = binomtest(won, won + lost).pvalue if won + lost else 1.0
        out.append(f"{won} / {lost}, p = {p:.2g}")
    return out


def main() -> None:
    present = [(f, label) for f, label in POLICIES if any((HERE / f).glob("rollouts-*.npz"))]
    results = {f: outcomes(f) for f, _ in present}
    table = {f: rows(results[f]) for f, _ in present}
    print("| policy | " + " | ".join(MODES) + " |\n|---|" + "---|" * len(MODES))
    for f, label in present:
        r = table[f]
        cells = [f"{100 * r[m].rate:.0f} % [{100 * r[m].lo:.1f}, {100 * r[m].hi:.1f}] ({r[m].n})" for m in MODES]
        print(f"| {label} (`{f}/`) | " + " | ".join(cells) + " |")
    print("\n| A vs B | " + " | ".join(f"{m}: A won / lost" for m in MODES) + " |\n|---|" + "---|" * len(MODES))
    for a, b in PAIRS:
        if a in results and b in results:
            print(f"| {a} vs {b} | " + " | ".join(paired(results[a], results[b])) + " |")

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(12, 4.2))
    width = 0.8 / len(present)
    for i, (f, label) in enumerate(present):
        r = table[f]
        x = np.arange(len(MODES)) + (i - (len(present) - 1) / 2) * width
        rate = np.array([r[m].rate for m in MODES])
        err = np.array([[r[m].rate - r[m].lo for m in MODES], [r[m].hi - r[m].rate for m in MODES]])
        ax.bar(x, 100 * rate, width, yerr=100 * err, capsize=2, label=label,
               hatch="//" if "camera" in label else None, color=f"C{i}")
    ax.set_xticks(np.arange(len(MODES)), [f"{m} bottles" for m in MODES])
    ax.set_ylabel("success [%] (Wilson 95 %)")
    ax.set_ylim(0, 105)
    ax.set_title("bottle_press_hidden_pose, act_tau, one seed each, the same 100 worlds")
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.tight_layout()
    fig.savefig(HERE / "success.png", dpi=120)
    print(f"\nwrote {HERE / 'success.png'}")


if __name__ == "__main__":
    main()
