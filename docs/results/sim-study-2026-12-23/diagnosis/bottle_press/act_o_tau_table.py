"""Per-source, per-hidden-mode numbers of a bottle_press trace (sim.trace's npz, which records
info:max_compression for bottle_press):
first contact, steps bearing, peak force, deepest compression, when the press stops deepening, TCP
height, lift-off, retreat, and the command - follower lead along the press direction (vertical),
which is the TCP of the command minus the TCP of the follower (forward kinematics, exact, not a
Jacobian), negative = the command lies below the follower (it pushes down).

    PYTHONPATH=$PWD python docs/results/sim-study-2026-12-23/diagnosis/bottle_press/act_o_tau_table.py \
        TRACE_NPZ [TRACE_NPZ ...] --out OUT_JSON
Several npz (other training seeds in the same worlds) are pooled per source, with the variant's
seed suffix dropped; the demo and the replays, the same in each, are taken from the first.
"""
import sim  # noqa: F401,I001  (sets XLA_FLAGS before jax initialises)
import argparse
import json
import re

import jax
import mujoco
import numpy as np

from sim.seeds import eval_keys
from sim.tasks import base, make

TASK = make("bottle_press")
CFG = TASK.config
DT = 0.02  # s per control step (sim.trace.DT)
F0 = 1.0  # N: "bearing", sim.trace's F0 for tasks without ink_force_floor (= BottlePressConfig.touch_force)
# the press has stopped deepening once the running deepest compression is within 1 mm of its final
# value: 1 mm is 4 % of collapse_depth, below the 5 mm buckle_depth's resolution of the story
DEEPEN_TOL = 0.001
# a lift-off counts as a retreat when the TCP rises 20 mm above its lowest point after it, as the
# operator's retreat (retreat_to 60 mm) and the success test (retreat_height 30 mm) both exceed
LIFT = 0.020


def bottle_poses(seed: int, n: int) -> np.ndarray:
    """(n, 3) cap pose (x, y, yaw) of evaluation worlds 0..n-1, drawn as BottlePress.reset_task
    draws it from the world's reset key (BottlePress.reset splits it 4 ways, task key second)."""
    out = []
    for key in eval_keys(seed, n):
        r_pose, _ = jax.random.split(jax.random.split(key, 4)[1])
        xy, yaw = base.uniform_planar_pose(r_pose, CFG.center, CFG.half_range, CFG.yaw_range)
        out.append([*np.asarray(xy), float(yaw)])
    return np.array(out)


def cap_contacts(q7: np.ndarray, compression: float, pose: np.ndarray) -> list[str]:
    """Names of the arm's geoms touching the cap at joints q7 with the cap pressed `compression`
    down (mujoco on the CPU, the scene's own contact filter)."""
    m = TASK.mj_model
    bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "bottle_base")
    cap = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "cap")
    slide = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "bottle_z")]
    m.body_pos[bid] = [pose[0], pose[1], CFG.top]
    m.body_quat[bid] = np.asarray(base.yaw_quat(pose[2]))
    md = mujoco.MjData(m)
    md.qpos[:] = np.asarray(TASK.robot.full_qpos(m.qpos0, q7.astype(np.float64)))
    md.qpos[slide] = -compression
    mujoco.mj_forward(m, md)
    hits = {c.geom2 if c.geom1 == cap else c.geom1 for c in md.contact[:md.ncon] if cap in (c.geom1, c.geom2)}
    return sorted(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in hits)


def tcp_of(q7: np.ndarray) -> np.ndarray:
    """(..., 3) TCP positions of joint vectors (..., 7) (forward kinematics on the task's model)."""
    m, rb = TASK.mj_model, TASK.robot
    md = mujoco.MjData(m)
    flat = q7.reshape(-1, q7.shape[-1]).astype(np.float64)
    out = np.empty((len(flat), 3))
    for i, q in enumerate(flat):
        md.qpos[:] = np.asarray(rb.full_qpos(m.qpos0, q))
        mujoco.mj_kinematics(m, md)
        out[i] = md.site_xpos[rb.tcp_site]
    return out.reshape(q7.shape[:-1] + (3,))


def per_episode(tr: dict, success: np.ndarray, poses: np.ndarray) -> list[dict]:
    force, tcp = tr["force"], tr["tcp"]
    comp = tr["info:max_compression"]
    cmd = tcp_of(tr["action"])
    lead_z = cmd[..., 2] - tcp_of(tr["qpos"])[..., 2]
    rows = []
    for n in range(len(force)):
        bear = force[n] > F0
        row = {"success": bool(success[n]), "touched": bool(bear.any()),
               "peak_force_N": float(force[n].max()), "bearing_steps": int(bear.sum()),
               "deepest_mm": float(comp[n, -1] * 1e3), "min_tcp_mm": float(tcp[n, :, 2].min() * 1e3),
               "final_tcp_mm": float(tcp[n, -1, 2] * 1e3),
               "retreated_end": bool(tcp[n, -1, 2] >= CFG.top + CFG.retreat_height),
               # how far the TCP is from the cap's centre where it presses hardest, and which
               # finger pads then touch the cap; the command's descent over the last second
               "offset_at_peak_mm": float(np.linalg.norm(tcp[n, int(np.argmax(force[n])), :2] - poses[n, :2]) * 1e3),
               "pads_at_peak": cap_contacts(tr["qpos"][n, int(np.argmax(force[n]))],
                                            float(comp[n, int(np.argmax(force[n]))]), poses[n]),
               "cmd_descent_last_s_mm": float((cmd[n, -51, 2] - cmd[n, -1, 2]) * 1e3)}
        if bear.any():
            first = int(np.argmax(bear))
            last = int(len(bear) - 1 - np.argmax(bear[::-1]))
            stop = max(first, int(np.argmax(comp[n] >= comp[n, -1] - DEEPEN_TOL)))
            lowest_after = tcp[n, last:, 2].min()
            rises = np.flatnonzero(tcp[n, last:, 2] >= lowest_after + LIFT)
            row.update(first_contact_s=first * DT, deepening_stops_s=stop * DT,
                       liftoff_s=(last + 1) * DT if last + 1 < len(bear) else None,
                       retreat_s=(last + int(rises[0])) * DT if len(rises) else None,
                       lead_z_bearing_mm=float(lead_z[n][bear].mean() * 1e3),
                       # while deepening (contact to the stop) and from the stop to lift-off
                       lead_z_pressing_mm=float(lead_z[n, first:stop + 1].mean() * 1e3),
                       lead_z_held_mm=(float(lead_z[n, stop + 1:last + 1].mean() * 1e3)
                                       if last > stop else None),
                       force_held_N=(float(force[n, stop + 1:last + 1].mean())
                                     if last > stop else None))
        # the second before first contact (or the episode's 2-3 s if none): the descent's lead
        a = int(row["first_contact_s"] / DT) if bear.any() else 150
        row["lead_z_before_mm"] = float(lead_z[n, max(a - 50, 0):a].mean() * 1e3)
        rows.append(row)
    return rows


def med(rows, key):
    v = [r[key] for r in rows if r.get(key) is not None]
    return (float(np.median(v)), len(v)) if v else (None, 0)


def summary(rows: list[dict]) -> dict:
    out = {"n": len(rows), "success": sum(r["success"] for r in rows),
           "touched": sum(r["touched"] for r in rows),
           "retreated_end": sum(r["retreated_end"] for r in rows),
           "over_25N": sum(r["peak_force_N"] > CFG.max_force for r in rows),
           "one_pad_at_peak": sum(len(r["pads_at_peak"]) == 1 for r in rows)}
    for key in ("first_contact_s", "bearing_steps", "peak_force_N", "deepest_mm", "deepening_stops_s",
                "min_tcp_mm", "final_tcp_mm", "liftoff_s", "retreat_s", "lead_z_before_mm",
                "lead_z_pressing_mm", "lead_z_held_mm", "lead_z_bearing_mm", "force_held_N",
                "offset_at_peak_mm", "cmd_descent_last_s_mm"):
        out[key], out[key + "_n"] = med(rows, key)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("npz", nargs="+")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    pooled: dict[str, dict[str, list]] = {}
    for i, path in enumerate(a.npz):
        d = np.load(path)
        meta = json.loads(open(path.replace(".npz", ".json")).read())["meta"]["args"]
        poses = bottle_poses(meta["seed"], meta["episodes"])
        sources = sorted({k.split("/")[0] for k in d.files})
        for src in sources:
            name = re.sub(r" seed \d+", "", src)
            if i and name in ("demo", "replay_follower", "replay_next"):
                continue
            tr = {k: d[f"{src}/traces/{k}"] for k in ("force", "tcp", "action", "qpos",
                                                       "info:max_compression")}
            rows = per_episode(tr, d[f"{src}/metrics/success"], poses)
            modes = d[f"{src}/modes"]
            for m, mode in enumerate(TASK.mode_names):
                pooled.setdefault(name, {}).setdefault(mode, []).extend(
                    r for r, k in zip(rows, modes, strict=True) if k == m)
    result = {src: {mode: {"summary": summary(rows), "episodes": rows}
                    for mode, rows in by_mode.items()} for src, by_mode in pooled.items()}
    with open(a.out, "w") as f:
        json.dump({"inputs": a.npz, "sources": result}, f, indent=1)
    for src, by_mode in result.items():
        for mode, r in by_mode.items():
            s = r["summary"]
            print(f"{src:16s} {mode:5s} ok {s['success']}/{s['n']} touch {s['touched']} "
                  f"ret {s['retreated_end']} >25N {s['over_25N']} | first {s['first_contact_s']} "
                  f"bear {s['bearing_steps']} peak {s['peak_force_N']:.1f} deep {s['deepest_mm']:.1f} "
                  f"stop {s['deepening_stops_s']} minz {s['min_tcp_mm']:.0f} endz {s['final_tcp_mm']:.0f} "
                  f"lift {s['liftoff_s']}({s['liftoff_s_n']}) retr {s['retreat_s']}({s['retreat_s_n']}) "
                  f"| lead before {s['lead_z_before_mm']} press {s['lead_z_pressing_mm']} "
                  f"held {s['lead_z_held_mm']} Fheld {s['force_held_N']} | off {s['offset_at_peak_mm']:.0f} "
                  f"1pad {s['one_pad_at_peak']} cmd_desc {s['cmd_descent_last_s_mm']:.1f}")


if __name__ == "__main__":
    main()
