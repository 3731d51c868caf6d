"""The crawl numbers of findings.md from sim.trace's board_wipe traces (trace_board_wipe.npz):
per source, success, pressing force, along-stroke speed and the command − follower lead at the
TCP before and on the stroke, beside the lead the board's friction needs
(μ × normal force / along-stroke servo stiffness).

    PYTHONPATH=$PWD python docs/results/sim-study-2026-12-23/diagnosis/crawl/crawl_table.py \
        OUT_JSON LABEL=TRACE_DIR[:FIELD=VALUE,...] ...

LABEL names a trace (its runtime or physics point); TRACE_DIR holds sim.trace's output; the
FIELD=VALUE settings after ":" are the --task-set it was traced with (the physics: μ, kp).
Beside OUT_JSON it draws OUT.png: the median eraser position along the stroke over time of seed
0's follower-target runs in every trace, and each source's speed before the stroke against its
push there.

Definitions (findings.md's table): "bearing" = normal force > F0 (ink_force_floor, 2 N);
"before the stroke" = bearing with the eraser face at s < −stroke_half, "on the stroke" = bearing
with |s| < stroke_half; speed = |Δs| / Δt over those steps. The lead is J(q_t) (command_t − q_t)
at the follower's pose q_t (6 arm joints, TCP positional Jacobian), split into its part along the
stroke (the board's x axis in the world, fitted per world from the operator's TCP track against
its face coordinates) and its vertical part (negative: command below the follower). The needed
lead is μ F / k_s: board friction μ (face_friction) times the source's mean bearing force over
k_s = 1 / (u^T J K^-1 J^T u), the servos' static stiffness along the stroke direction u at the
source's median bearing pose (K = diag(servo kp), as sim.cue.tool_stiffness), the other TCP
directions free (findings.md's figure; `needed_lead_held_mm`: with them held, u^T (J K^-1 J^T)^-1 u).
The push is the servos' static force along the stroke on a TCP held where it is,
u^T (J K^-1 J^T)^-1 J (command − q) per step: it counts the vertical lead too, which the arm's
stiffness couples into the stroke direction (K_xz ≈ −540 N/m: a command below the follower
pushes forward); `push_over_friction_before` is its mean over μ F's before the stroke, and
`push_per_speed_before_N_s_m` its mean over the mean speed there (a drag, if the motion were
viscous). The same held-TCP map (J K^-1 J^T)^-1 J K^-1 of other joint torques: `push_gravity_before_N`
(the gravity-holding torque; `push_net_gravity_before_N` = push less it), `push_effort_before_N`
(the motor torque the effort reports: back-EMF included, gearbox friction not; and net of
gravity), `frictionloss_band_before_N` (the along-stroke force the MJCF joint frictionloss can
hold); `damping_*_along_N_s_m` the joints' viscous damping at the TCP. OUT_JSON's "fits": speed
against each push over every cell (slope, intercept, r, 1 / slope).
"""
import sim  # noqa: F401,I001  (sets XLA_FLAGS before jax initialises)
import json
import pathlib
import sys

import mujoco
import numpy as np

from sim.cue import tcp_jacobian
from sim.report import pyplot
from sim.trace import DT, build_task


def stroke_directions(tcp: np.ndarray, face: np.ndarray) -> np.ndarray:
    """(N, 2) unit stroke direction in the world per world: least squares of the TCP's xy on the
    face's (s, lateral) board coordinates over the episode (the board frame is a planar rotation)."""
    out = []
    for xy, sl in zip(tcp[..., :2], face, strict=True):
        a = np.column_stack([np.ones(len(sl)), sl])
        coef = np.linalg.lstsq(a, xy, rcond=None)[0]  # rows: offset, d xy / d s, d xy / d lat
        out.append(coef[1] / np.linalg.norm(coef[1]))
    return np.array(out)


def source_row(task, d, src: str, u: np.ndarray) -> dict:
    cfg = task.config
    tr = {k.split("/")[-1]: d[k] for k in d.files if k.startswith(f"{src}/traces/")}
    force, s = tr["force"], tr["info:face_prev"][..., 0]
    bearing = force > cfg.ink_force_floor
    before = bearing & (s < -cfg.stroke_half)
    on = bearing & (np.abs(s) < cfg.stroke_half)
    speed = np.abs(np.diff(s, axis=1, prepend=s[:, :1])) / DT * 1e3  # mm/s
    dq = (tr["action"] - tr["qpos"])[..., :6]
    n, t = force.shape
    kp = np.asarray(cfg.servo.kp, np.float64)[:6]
    kp_inv = np.diag(1.0 / kp)
    gravity = GravityTorque(task)
    frictionloss = task.mj_model.dof_frictionloss[task.robot.arm_dof_adr]
    lead = np.zeros((n, t, 3))
    # TCP forces [N] (n, t, 3) of joint torques on a TCP held where it is: the servo deflection
    # K (command - q), the gravity-holding torque, the motor torque the effort reports
    spring, held_g, held_e = (np.zeros((n, t, 3)) for _ in range(3))
    band = np.zeros((n, t))  # along-stroke force the MJCF joint frictionloss can hold [N]
    for i in range(n):
        for j in range(t):
            if bearing[i, j]:
                jp = tcp_jacobian(task, tr["qpos"][i, j])
                lead[i, j] = jp @ dq[i, j]
                # (J K_q^-1 J^T)^-1 J K_q^-1: joint torque -> the servos' static force on a TCP held
                # where it is (of K (command - q): (J K_q^-1 J^T)^-1 J (command - q), K = (J K_q^-1 J^T)^-1)
                held = np.linalg.solve(jp @ kp_inv @ jp.T, jp @ kp_inv)
                spring[i, j] = held @ (kp * dq[i, j])
                held_g[i, j] = held @ gravity(tr["qpos"][i, j])[:6]
                held_e[i, j] = held @ tr["effort"][i, j, :6]
                band[i, j] = np.abs(u[i] @ held[:2]) @ frictionloss
    along = np.einsum("ntk,nk->nt", lead[..., :2], u) * 1e3  # mm
    push = np.einsum("ntk,nk->nt", spring[..., :2], u)  # N along the stroke, the vertical lead's part too
    push_g = np.einsum("ntk,nk->nt", held_g[..., :2], u)  # the part of it that holds the arm up
    push_e = np.einsum("ntk,nk->nt", held_e[..., :2], u)
    vertical = lead[..., 2] * 1e3
    f = _mean(force, bearing)
    q_med = np.median(tr["qpos"][bearing], 0) if bearing.any() else tr["qpos"][:, 0].mean(0)
    jp = tcp_jacobian(task, q_med)
    compliance = jp @ np.diag(1.0 / np.asarray(cfg.servo.kp, np.float64)[:6]) @ jp.T
    u3 = np.r_[u.mean(0) / np.linalg.norm(u.mean(0)), 0.0]
    k_s = 1.0 / (u3 @ compliance @ u3)  # the other TCP directions free
    k_held = u3 @ np.linalg.inv(compliance) @ u3  # the TCP held vertically and sideways (the board)
    reached = (bearing & (s >= -cfg.stroke_half)).any(1)
    row = {"success": int(np.sum(d[f"{src}/metrics/success"])), "n": int(n),
            "force_bearing_N": f,
            "speed_before_mm_s": _mean(speed, before), "speed_on_mm_s": _mean(speed, on),
            "lead_along_before_mm": _mean(along, before), "lead_z_before_mm": _mean(vertical, before),
            "lead_along_on_mm": _mean(along, on), "lead_z_on_mm": _mean(vertical, on),
            "reach_stroke": int(reached.sum()), "final_s_median_mm": float(np.median(s[:, -1]) * 1e3),
            "k_along_N_m": float(k_s), "k_along_held_N_m": float(k_held),
            "mu": float(cfg.face_friction),
            "needed_lead_mm": None if f is None else float(cfg.face_friction * f / k_s * 1e3),
            "needed_lead_held_mm": None if f is None else float(cfg.face_friction * f / k_held * 1e3),
            "push_before_N": _mean(push, before),
            "friction_before_N": _mean(cfg.face_friction * force, before),
            "push_over_friction_before": (None if not before.any() else
                                          float(push[before].mean() / (cfg.face_friction * force[before]).mean())),
            "speed_vs_lead_before": speed_by_lead(along[before], speed[before])}
    row.update({"push_gravity_before_N": _mean(push_g, before),
                "push_net_gravity_before_N": _mean(push - push_g, before),
                "push_effort_before_N": _mean(push_e, before),
                "push_effort_net_gravity_before_N": _mean(push_e - push_g, before),
                "frictionloss_band_before_N": _mean(band, before),
                **tcp_damping(task, jp, u3)})
    v = row["speed_before_mm_s"]
    row["push_per_speed_before_N_s_m"] = None if not v else row["push_before_N"] / (v * 1e-3)
    return row


class GravityTorque:
    """Joint torque (7,) that holds the arm at rest in pose q7 against gravity: qfrc_bias at zero
    velocity, as ContactTask._gravity_torque computes it (one MjData kept for the many calls)."""

    def __init__(self, task):
        self.task, self.data = task, mujoco.MjData(task.mj_model)

    def __call__(self, q7: np.ndarray) -> np.ndarray:
        m, rb = self.task.mj_model, self.task.robot
        self.data.qpos[:] = np.asarray(rb.full_qpos(m.qpos0, np.asarray(q7, np.float64)))
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(m, self.data)
        return self.data.qfrc_bias[rb.dof_adr].copy()


def tcp_damping(task, jp: np.ndarray, u3: np.ndarray) -> dict:
    """Viscous drag along the stroke [N*s/m] at the TCP of the joints' MJCF damping and of the
    servos' back-EMF term alone, the TCP's other directions held ((J D^-1 J^T)^-1 as for kp)."""
    out = {}
    for name, d in (("mjcf", task.mj_model.dof_damping[task.robot.arm_dof_adr]),
                    ("back_emf", np.asarray(task.config.servo.back_emf_damping)[:6])):
        out[f"damping_{name}_along_N_s_m"] = float(u3 @ np.linalg.inv(jp @ np.diag(1.0 / d) @ jp.T) @ u3)
    return out


PUSHES = ("push_before_N", "push_net_gravity_before_N", "push_effort_before_N",
          "push_effort_net_gravity_before_N")


def speed_fits(table: dict) -> dict:
    """Per push estimate: least squares of speed before the stroke on it over every cell (label,
    source) with bearing steps there, the replays of follower_{t+1} left out as in the figure;
    drag = 1 / slope, and the median through-origin ratio push / speed."""
    rows = [r for t in table.values() for src, r in t["sources"].items()
            if r["push_before_N"] is not None and not src.startswith("replay_next")]
    v = np.array([r["speed_before_mm_s"] for r in rows]) * 1e-3
    out = {"cells": len(rows)}
    for key in PUSHES:
        x = np.array([r[key] for r in rows])
        slope, icpt = np.polyfit(x, v, 1)
        out[key] = {"slope_mm_s_per_N": float(slope * 1e3), "intercept_mm_s": float(icpt * 1e3),
                    "r": float(np.corrcoef(x, v)[0, 1]), "drag_N_s_m": float(1.0 / slope),
                    "push_at_zero_speed_N": float(-icpt / slope),
                    "median_ratio_N_s_m": float(np.median(x / v))}
    return out


LEAD_BINS_MM = np.arange(0.0, 22.0, 2.0)  # 2 mm bins over the leads seen before the stroke (0-20)


def speed_by_lead(lead: np.ndarray, speed: np.ndarray) -> dict:
    """Median speed [mm/s] and step count per 2 mm bin of the lead along the stroke (bin starts)."""
    out = {}
    for lo in LEAD_BINS_MM:
        sel = (lead >= lo) & (lead < lo + 2.0)
        if sel.sum() >= 10:  # a median of fewer steps says little (one world's few steps)
            out[f"{lo:g}"] = {"median_speed_mm_s": float(np.median(speed[sel])), "steps": int(sel.sum())}
    return out


def _mean(x, mask):
    return float(x[mask].mean()) if mask.any() else None


def main(out_json: str, *specs: str) -> dict:
    table = {}
    for spec in specs:
        label, _, rest = spec.partition("=")
        folder, _, settings = rest.partition(":")
        task = build_task("board_wipe", [a for a in settings.split(",") if a])
        d = np.load(pathlib.Path(folder) / "trace_board_wipe.npz")
        meta = json.loads((pathlib.Path(folder) / "trace_board_wipe.json").read_text())["meta"]
        sources = sorted({k.split("/")[0] for k in d.files})
        u = stroke_directions(d["demo/traces/tcp"], d["demo/traces/info:face_prev"])
        table[label] = {"trace": folder, "task_set": settings, "commit": meta.get("commit"),
                        "runtime_set": meta["args"].get("runtime_set", []),
                        "sources": {src: source_row(task, d, src, u) for src in sources}}
        print(label, flush=True)
    table["fits"] = speed_fits(table)
    pathlib.Path(out_json).write_text(json.dumps(table, indent=1))
    table.pop("fits")
    plot(table, pathlib.Path(out_json).with_suffix(".png"))
    return table


def plot(table: dict, path: pathlib.Path) -> None:
    """Median s(t) of seed 0's act_o and act_o_tau in every trace (the friction points' runs are
    seed 0 alone, so unlabelled), and every source's speed before the stroke against its push."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.5))
    for ax, variant in zip(axes, ("act_o", "act_o_tau"), strict=False):
        for i, (label, t) in enumerate(table.items()):
            d = np.load(pathlib.Path(t["trace"]) / "trace_board_wipe.npz")
            for src in (f"{variant} seed 0", variant):
                if f"{src}/traces/info:face_prev" in d.files:
                    s = np.median(d[f"{src}/traces/info:face_prev"][..., 0], 0) * 1e3
                    ax.plot(np.arange(len(s)) * DT, s, color=f"C{i}", label=label)
        for y in (-60, 60):
            ax.axhline(y, color="grey", lw=0.6, ls=":")
        ax.set(title=f"{variant} seed 0: median eraser s [mm] (dotted: stroke ends)",
               xlabel="time [s]", ylim=(-120, 70))
    axes[0].legend(fontsize=8)
    ax = axes[2]
    for i, t in enumerate(table.values()):
        for src, r in t["sources"].items():
            if r["push_before_N"] is None or src.startswith("replay_next"):
                continue
            marker = "o" if src.startswith("act_o") else "s" if src == "act" else "*"
            ax.scatter(r["push_before_N"], r["speed_before_mm_s"], color=f"C{i}", marker=marker,
                       s=60 if marker == "*" else 25)
    ax.set(title="before the stroke, every source (o: act_o*, s: act, *: demo / replay)",
           xlabel="servo push along the stroke [N]", ylabel="eraser speed [mm/s]")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


if __name__ == "__main__":
    main(*sys.argv[1:])
