"""Joint backends for the emulator: what physically moves when the servos are commanded.

A backend holds the 7 joints of one arm in joint convention (rad) and advances them to a wall
clock time given each joint's target, whether it is torqued, and its current cap. Both backends
return the joint current (A, summed over master + shadow) so the servos can report it.

- `FirstOrderJoints` (default): a velocity-limited first-order lag, current ~ Kp * error.
- `ScriptedJoints`: torque-off joints follow a scripted motion (a human moving the leader).
- `hw.emulator.mujoco_backend.MujocoJoints`: the ViperX-300s of sim/ (imported lazily).
"""

from __future__ import annotations

import math

import numpy as np

# A position-controlled XM540 settles a step in ~0.1 s: tau = 30 ms (2-3 tau to settle).
TAU_S = 0.03
# Current per rad of position error (A/rad): 0.1 rad of error draws 0.5 A, about what an arm
# joint holding against gravity draws; saturates at the current cap.
KP_A_PER_RAD = 5.0
SUBSTEP_S = 0.002


class FirstOrderJoints:
    def __init__(self, q0, vmax):
        self.q = np.array(q0, dtype=np.float64)
        self.qd = np.zeros_like(self.q)
        self.current = np.zeros_like(self.q)
        self.vmax = np.broadcast_to(np.asarray(vmax, dtype=np.float64), self.q.shape).copy()
        self.load = np.zeros_like(self.q)  # A drawn to hold an external load (gravity, a push)
        self.t = None

    def _free_motion(self, t: float, mask: np.ndarray) -> None:
        """Torque-off joints: stay where they are (no gravity in this model)."""
        self.qd[mask] = 0.0

    def advance(self, t: float, target, torque, current_cap) -> None:
        if self.t is None:
            self.t = t
            return
        target = np.asarray(target, dtype=np.float64)
        torque = np.asarray(torque, dtype=bool)
        cap = np.asarray(current_cap, dtype=np.float64)
        # exact first-order step, velocity-limited: stable for any dt, so a long idle gap is
        # crossed in at most 50 substeps instead of thousands
        sub = max(SUBSTEP_S, (t - self.t) / 50.0)
        while self.t < t:
            dt = min(sub, t - self.t)
            self.t += dt
            err = target - self.q
            dq = np.clip(err * -math.expm1(-dt / TAU_S), -self.vmax * dt, self.vmax * dt)
            dq = np.where(torque, dq, 0.0)
            self.q = self.q + dq
            self.qd = dq / dt
            self.current = np.where(torque, np.clip(KP_A_PER_RAD * err + self.load, -cap, cap), 0.0)
            if not torque.all():
                self._free_motion(self.t, ~torque)

    def object_pose(self):
        return None

    def info(self) -> dict:
        return {"kind": type(self).__name__}


class ScriptedJoints(FirstOrderJoints):
    """Limp joints follow q(t) = center + amp * sin(2 pi f t + phase): an operator moving the
    leader arm. Torqued joints behave like `FirstOrderJoints`."""

    def __init__(self, q0, vmax, center, amp, freq_hz, phase=None):
        super().__init__(q0, vmax)
        self.center = np.asarray(center, dtype=np.float64)
        self.amp = np.asarray(amp, dtype=np.float64)
        self.freq = np.asarray(freq_hz, dtype=np.float64)
        self.phase = np.zeros_like(self.q) if phase is None else np.asarray(phase, dtype=np.float64)
        self.t0 = None

    def _free_motion(self, t: float, mask: np.ndarray) -> None:
        if self.t0 is None:
            self.t0 = t
        w = 2.0 * math.pi * self.freq
        s = w * (t - self.t0) + self.phase
        q = self.center + self.amp * np.sin(s)
        qd = self.amp * w * np.cos(s)
        self.q[mask] = q[mask]
        self.qd[mask] = qd[mask]
