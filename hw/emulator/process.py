"""Start the emulator in a child process and talk to its control channel."""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import tempfile
import time
from multiprocessing.connection import Client


class EmulatorClient:
    """JSON request/reply over the emulator's Unix socket (no pickle)."""

    def __init__(self, control_path: str):
        self.conn = Client(control_path, family="AF_UNIX")

    def call(self, cmd: str, **kw):
        self.conn.send_bytes(json.dumps({"cmd": cmd, **kw}).encode())
        reply = json.loads(self.conn.recv_bytes())
        if not reply["ok"]:
            raise RuntimeError(f"emulator refused {cmd}: {reply['error']}")
        return reply["result"]

    def fault(self, bus: str, dxl_id: int, kind: str, delay_ms: float = 0.0, count: int = -1) -> None:
        self.call("fault", bus=bus, id=dxl_id, kind=kind, delay_ms=delay_ms, count=count)

    def clear_faults(self) -> None:
        self.call("clear_faults")

    def writes(self, bus: str | None = None, since: int = 0) -> list[dict]:
        return self.call("writes", bus=bus, since=since)

    def goal_writes(self, bus: str) -> list[dict]:
        """Every Goal Position write (WRITE or SYNC_WRITE) the bus received, in order."""
        return [w for w in self.writes(bus) if w["addr"] == 116 and w["size"] == 4]

    def reg(self, bus: str, dxl_id: int, item: str) -> int:
        return self.call("reg", bus=bus, id=dxl_id, item=item)

    def regs(self, bus: str, item: str) -> dict[int, int]:
        return {int(k): v for k, v in self.call("regs", bus=bus, item=item).items()}

    def joints(self, bus: str) -> dict:
        return self.call("joints", bus=bus)

    def load(self, bus: str, joint: int, amps: float) -> None:
        """An external load on a joint: the torqued servos draw `amps` (A, master + shadow)."""
        self.call("load", bus=bus, joint=joint, amps=amps)

    def object_pose(self, bus: str):
        return self.call("object_pose", bus=bus)

    def close(self) -> None:
        self.conn.close()


def follower_bus(name: str = "follower", **backend) -> dict:
    return {"name": name, "arm": "vx300s_follower", "backend": backend or {"kind": "first_order"}}


def mujoco_follower_bus(task: str = "foam_stop", seed: int = 0, q0=None, name: str = "follower") -> dict:
    """The follower backed by sim/'s MuJoCo ViperX-300s in a task scene (gripper in sim's range)."""
    # default start: the sleep pose (folded, shoulder on its limit): with torque off the
    # simulated arm falls under gravity like the real one, so it should start where it rests
    from hw.arms import VX300S_SIM

    q0 = [*VX300S_SIM.sleep_pose, VX300S_SIM.gripper.close] if q0 is None else q0
    backend = {"kind": "mujoco", "task": task, "seed": seed, "q0": [float(v) for v in q0]}
    return {"name": name, "arm": "vx300s_sim", "backend": backend}


def leader_bus(name: str = "leader", amp=(0.4, 0.3, 0.3, 0.3, 0.3, 0.4, 0.4), freq_hz=0.25) -> dict:
    """A leader arm that an 'operator' moves: limp joints follow sines around a mid pose."""
    center = [0.0, -0.6, 0.6, 0.0, 0.3, 0.0, 0.39]
    n = len(center)
    return {"name": name, "arm": "wx250s_leader",
            "backend": {"kind": "scripted", "q0": center, "center": center, "amp": list(amp),
                        "freq_hz": [freq_hz * (1 + 0.1 * i) for i in range(n)],
                        "phase": [0.5 * i for i in range(n)]}}


class EmulatorProcess:
    """Context manager: `with EmulatorProcess([follower_bus()], latency_ms=1.0) as emu:` gives
    `emu.ports[name]` (pty paths for the SDK) and `emu.client` (the control channel)."""

    def __init__(self, buses: list[dict], baud: int = 1_000_000, latency_ms: float = 1.0,
                 start_timeout_s: float = 30.0, rt_priority: int | None = None):
        self.spec = {"buses": buses, "baud": baud, "latency_ms": latency_ms, "rt_priority": rt_priority}
        self.start_timeout_s = start_timeout_s
        self.proc = None
        self.ports: dict[str, str] = {}
        self.client: EmulatorClient | None = None
        self.control_path: str | None = None
        self._tmp = None

    def start(self) -> EmulatorProcess:
        if any(b.get("backend", {}).get("kind") == "mujoco" for b in self.spec["buses"]):
            # importing sim + jax and compiling the task's metrics takes a while on a busy CPU
            self.start_timeout_s = max(self.start_timeout_s, 180.0)
        self._tmp = tempfile.TemporaryDirectory(prefix="dxl-emu-")
        control = os.path.join(self._tmp.name, "control.sock")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "hw.emulator", "--spec", json.dumps(self.spec), "--control", control],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        deadline = time.monotonic() + self.start_timeout_s
        line = ""
        while time.monotonic() < deadline:
            r, _, _ = select.select([self.proc.stdout], [], [], 0.1)
            if r:
                line = self.proc.stdout.readline()
                if line.startswith('{"ports"'):
                    break  # other lines are libraries talking (e.g. MuJoCo's warp notice)
                if not line:
                    break
                line = ""
            if self.proc.poll() is not None:
                break
        if not line:
            err = self.proc.stderr.read() if self.proc.poll() is not None else ""
            self.stop()
            raise RuntimeError(f"servo emulator did not start: {err.strip() or 'timed out'}")
        info = json.loads(line)
        self.ports = info["ports"]
        self.control_path = info["control"]  # for other processes (hw.deploy --env-state emulator:...)
        self.client = EmulatorClient(info["control"])
        return self

    def stop(self) -> None:
        if self.client is not None:
            try:
                self.client.call("stop")
            except (OSError, EOFError, RuntimeError):
                pass
            self.client.close()
            self.client = None
        if self.proc is not None:
            try:
                self.proc.wait(timeout=3)
            except subprocess.TimeoutExpired:
                self.proc.terminate()
                self.proc.wait(timeout=3)
            for f in (self.proc.stdout, self.proc.stderr):
                if f:
                    f.close()
            self.proc = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> EmulatorProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
