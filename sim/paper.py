"""The paper's real-robot results (../shared/paper/beyond-implicit-force.tex), the one home of
its numbers in this repository.

Table `tab:performance_table` (ALOHA Solo, four ACT variants): success per task and column with
the rollouts per cell from its header and caption: Soft Bottle Press n = 10 per stiffness mode
(n_total = 80: 20 per variant, "Overall" pools both modes), Plug Insertion n = 10 (n_total = 40),
Board Wipe n = 20 (n_total = 80). Foam Stop has no rate: the paper shows end-effector Fₓ over the
episode (`fig:torque_plot`, n = 10 per variant and height mode, 120 in all), which the report's
foam_force.png reproduces.

Each column names the simulated cell it compares with: (task, hidden mode, success metric) as
sim.report's rows have them ("all" pools the modes; plug insertion's "1-Step" is the
`success_1attempt` metric, "1 OR 2-Steps" `success_2attempt`).
"""

from __future__ import annotations

from dataclasses import dataclass

# The paper's names of the variants, in its row order.
VARIANT_NAMES = {"act": "Base ACT", "act_tau": "ACT + Torque", "act_o": "ACT-o",
                 "act_o_tau": "ACT-o + Torque"}


@dataclass(frozen=True)
class PaperColumn:
    title: str  # the paper's column, e.g. "Soft Bottle Press, Low-Stiffness"
    task: str
    mode: str
    metric: str
    n: int  # real-robot rollouts per variant in this column
    rates: dict[str, float]  # variant -> success rate in [0, 1]

    def successes(self, variant: str) -> int:
        """Successful rollouts behind the paper's percentage (rate x n is a whole number in every
        cell of the table)."""
        return round(self.rates[variant] * self.n)


def _col(title, task, mode, metric, n, act, act_tau, act_o, act_o_tau) -> PaperColumn:
    return PaperColumn(title, task, mode, metric, n, {"act": act / 100, "act_tau": act_tau / 100,
                                                      "act_o": act_o / 100,
                                                      "act_o_tau": act_o_tau / 100})


# Rows of the table: Base ACT, ACT + Torque, ACT-o, ACT-o + Torque (percent as printed).
PAPER_TABLE: tuple[PaperColumn, ...] = (
    _col("Soft Bottle Press, Overall", "bottle_press", "all", "success", 20, 50, 70, 25, 75),
    _col("Soft Bottle Press, Low-Stiffness", "bottle_press", "soft", "success", 10, 100, 60, 50, 80),
    _col("Soft Bottle Press, High-Stiffness", "bottle_press", "stiff", "success", 10, 0, 80, 0, 70),
    _col("Plug Insertion, 1-Step", "plug_insert", "all", "success_1attempt", 10, 20, 40, 0, 10),
    _col("Plug Insertion, 1 OR 2-Steps", "plug_insert", "all", "success_2attempt", 10, 30, 70, 0, 50),
    _col("Board Wipe, Overall", "board_wipe", "all", "success", 20, 60, 90, 15, 95),
)

# Foam Stop, in words (the paper gives a figure, no table).
FOAM_STOP_FINDING = ("all variants stop near the foam's height; the +τ variants settle closer to "
                     "the demonstrations' final Fₓ equilibrium (fig. torque_plot, n = 10 per "
                     "variant and height mode)")
