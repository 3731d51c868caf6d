"""Counterfactual split (board_wipe): the demos' mean leader-follower lag as a TCP displacement,
split into its vertical part (press deeper) and its horizontal part (lead along the stroke), each
mapped back to joint offsets (6-D pseudo-inverse, no rotation) and added to every command of a
follower-target run (sim.trace.LeadOffset), in the same 12 evaluation worlds as sim.trace.

    PYTHONPATH=$PWD python docs/results/sim-study-2026-12-23/diagnosis/split_lead.py \
        RUN_DIR TRACE_NPZ OUT_JSON      # TRACE_NPZ: sim.trace's trace_board_wipe.npz
"""
import sim  # noqa: F401,I001  (sets XLA_FLAGS before jax initialises)
import json
import pathlib
import sys

import mujoco
import numpy as np

from sim.controllers import policy_controller
from sim.eval import ProgramCache, evaluate_controller
from sim.runs import load_policy
from sim.tasks import make
from sim.trace import LeadOffset, stroke_frame, summarize

NAMES = ("action", "qpos", "effort", "tcp", "force", "info:face_prev", "info:ink_work",
         "info:board_top")


def tcp_jacobian(task, q7: np.ndarray) -> np.ndarray:
    """(6, 6) TCP Jacobian (linear rows, then angular) over the six arm joints at pose q7."""
    m, rb = task.mj_model, task.robot
    md = mujoco.MjData(m)
    md.qpos[:] = np.asarray(rb.full_qpos(m.qpos0, q7.astype(np.float64)))
    mujoco.mj_kinematics(m, md)
    mujoco.mj_comPos(m, md)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, md, jp, jr, rb.tcp_site)
    return np.vstack([jp, jr])[:, rb.arm_dof_adr]


def main(run_dir: str, trace_npz: str, out_json: str) -> dict:
    task = make("board_wipe")
    d = np.load(trace_npz)
    bear = d["demo/traces/force"] > task.config.ink_force_floor
    lag = (d["demo/traces/action"] - d["demo/traces/qpos"])[bear].mean(0)
    jac = tcp_jacobian(task, np.median(d["demo/traces/qpos"][bear], 0))
    dx = jac @ lag[:6]
    print("lag as TCP displacement [mm, mrad]", np.round(dx[:3] * 1e3, 2), np.round(dx[3:] * 1e3, 1))
    pinv = np.linalg.pinv(jac)

    def joints(v):
        out = np.zeros(7, np.float32)
        out[:6] = pinv @ v
        return out

    offsets = {"vertical": joints(np.r_[0, 0, dx[2], 0, 0, 0]),
               "horizontal": joints(np.r_[dx[0], dx[1], 0, 0, 0, 0])}
    policy = load_policy(pathlib.Path(run_dir))
    ctrl, params = policy_controller(policy)
    cache, res = ProgramCache(), {}
    for name, off in offsets.items():
        r = evaluate_controller(task, LeadOffset(ctrl), {"policy": params, "offset": off},
                                episodes=len(bear), seed=0, variant=name,
                                obs_keys=policy.config.model.obs_keys(), record=NAMES,
                                show_progress=False, programs=cache, program_key="offset")
        modes = np.array([list(task.mode_names).index(mm) for mm in r.outcomes.modes])
        data = {name: {"traces": r.traces, "metrics": dict(r.outcomes.success), "modes": modes}}
        row = summarize(task, data)[name]
        row["final_s_mm"] = np.round(stroke_frame(task, r.traces)["s"][:, -1] * 1e3).tolist()
        row["offset_rad"] = off.tolist()
        row["tcp_offset_mm"] = (dx[:3] * 1e3).tolist()
        res[name] = row
        print(name, {k: v for k, v in row.items() if k not in ("modes", "lag_bearing_rad",
                                                            "lag_max_abs_rad")})
    pathlib.Path(out_json).write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main(*sys.argv[1:4])
