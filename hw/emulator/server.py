"""The emulator process: one pseudo-terminal per bus, replies released on the modelled wire
schedule, and a control channel (JSON over a Unix socket) for faults and inspection.

It runs in its own process because the SDK's receive loop busy-waits: an emulator thread in the
host process would fight it for the GIL and distort every timing.
"""

from __future__ import annotations

import json
import os
import select
import signal
import sys
import threading
import time
import tty
from multiprocessing.connection import Listener

import numpy as np

from hw import arms as arms_mod
from hw import control_table as ct
from hw import protocol as p
from hw import units
from hw.emulator.bus import ArmBus
from hw.emulator.dynamics import FirstOrderJoints, ScriptedJoints

DEFAULT_MOUNT_OFFSETS = {3: 37, 5: -23}  # shadow motors sit a few ticks off their masters


def default_q0(arm: arms_mod.ArmConfig) -> list[float]:
    grip = arm.gripper.close + 0.5 * (arm.gripper.open - arm.gripper.close)
    return [*arm.sleep_pose, grip]


def make_backend(arm: arms_mod.ArmConfig, spec: dict):
    kind = spec.get("kind", "first_order")
    q0 = spec.get("q0") or default_q0(arm)
    vmax = arm.velocity_limit * units.RAD_S_PER_VEL_UNIT
    if kind == "first_order":
        return FirstOrderJoints(q0, vmax)
    if kind == "scripted":
        return ScriptedJoints(q0, vmax, spec.get("center", q0), spec["amp"], spec["freq_hz"], spec.get("phase"))
    if kind == "mujoco":
        from hw.emulator.mujoco_backend import MujocoJoints  # imports sim lazily

        return MujocoJoints(spec.get("q0"), **{k: v for k, v in spec.items() if k not in ("kind", "q0")})
    raise ValueError(f"unknown backend kind {kind!r}; choose first_order, scripted or mujoco")


class EmulatorServer:
    def __init__(self, spec: dict):
        baud = int(spec.get("baud", 1_000_000))
        latency_ms = float(spec.get("latency_ms", 0.0))
        self.buses: dict[str, ArmBus] = {}
        self.fds: dict[int, tuple[ArmBus, p.PacketParser]] = {}
        self.ports: dict[str, str] = {}
        self._slaves = []
        for i, b in enumerate(spec["buses"]):
            arm = arms_mod.ARMS[b["arm"]]
            offsets = {int(k): v for k, v in b.get("mount_offsets", DEFAULT_MOUNT_OFFSETS).items()}
            bus = ArmBus(b["name"], arm, make_backend(arm, b.get("backend", {})), offsets,
                         baud=baud, latency_ms=latency_ms, seed=i)
            master, slave = os.openpty()
            tty.setraw(slave)
            # keep the slave open ourselves so the SDK may close and re-open the port
            self._slaves.append(slave)
            self.buses[bus.name] = bus
            self.fds[master] = (bus, p.PacketParser())
            self.ports[bus.name] = os.ttyname(slave)
        self.lock = threading.Lock()
        self.stopping = threading.Event()
        self.busy_until = {fd: 0.0 for fd in self.fds}

    # -- serial side -------------------------------------------------------------------------

    def serve(self) -> None:
        fds = list(self.fds)
        while not self.stopping.is_set():
            ready, _, _ = select.select(fds, [], [], 0.02)
            if not ready:  # idle: keep physics and the Bus Watchdog current
                with self.lock:
                    now = time.perf_counter()
                    for bus in self.buses.values():
                        bus.update(now)
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    continue
                self._on_bytes(fd, data)

    def _on_bytes(self, fd: int, data: bytes) -> None:
        bus, parser = self.fds[fd]
        out = []
        with self.lock:
            for pkt in parser.feed(data):
                t = max(time.perf_counter(), self.busy_until[fd])
                replies = bus.handle(pkt, t)
                cursor = t + bus.wire_time(len(pkt.raw))
                for r in replies:
                    cursor += r.return_delay_s + r.extra_delay_s + bus.wire_time(len(r.data))
                    out.append((cursor + bus.latency_s, r.data))
                self.busy_until[fd] = cursor
        # Coalesce back-to-back status packets into one write at the last one's due time (the USB
        # adapter buffers them anyway); a late reply starts a new chunk at its own time.
        chunks: list[tuple[float, bytes]] = []
        for due, payload in out:
            if chunks and due - chunks[-1][0] < 1e-3:
                chunks[-1] = (due, chunks[-1][1] + payload)
            else:
                chunks.append((due, payload))
        for due, payload in chunks:
            wait = due - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            os.write(fd, payload)

    # -- control side ------------------------------------------------------------------------

    def command(self, msg: dict):
        cmd = msg["cmd"]
        with self.lock:
            now = time.perf_counter()
            for bus in self.buses.values():
                bus.update(now)
            if cmd == "ports":
                return self.ports
            if cmd == "fault":
                self.buses[msg["bus"]].set_fault(int(msg["id"]), msg["kind"], float(msg.get("delay_ms", 0.0)),
                                                 int(msg.get("count", -1)))
                return True
            if cmd == "clear_faults":
                for bus in self.buses.values():
                    bus.clear_faults()
                return True
            if cmd == "writes":
                since = int(msg.get("since", 0))
                return [w for bus in self.buses.values() for w in bus.writes][since:] if msg.get("bus") is None \
                    else self.buses[msg["bus"]].writes[since:]
            if cmd == "reg":
                item = ct.ALL_ITEMS[msg["item"]]
                return self.buses[msg["bus"]].servos[int(msg["id"])].get(item)
            if cmd == "regs":
                item = ct.ALL_ITEMS[msg["item"]]
                return {str(i): sv.get(item) for i, sv in self.buses[msg["bus"]].servos.items()}
            if cmd == "joints":
                return self.buses[msg["bus"]].joint_state()
            if cmd == "object_pose":
                pose = self.buses[msg["bus"]].backend.object_pose()
                return None if pose is None else np.asarray(pose).tolist()
            if cmd == "load":
                self.buses[msg["bus"]].backend.load[int(msg["joint"])] = float(msg["amps"])
                return True
            if cmd == "backend":
                return self.buses[msg["bus"]].backend.info()
            if cmd == "stop":
                self.stopping.set()
                return True
        raise ValueError(f"unknown command {cmd!r}")

    def serve_control(self, path: str) -> None:
        listener = Listener(path, family="AF_UNIX")

        def client(conn):
            with conn:
                while True:
                    try:
                        msg = json.loads(conn.recv_bytes())
                    except (EOFError, OSError):
                        return
                    try:
                        reply = {"ok": True, "result": self.command(msg)}
                    except Exception as e:  # the error goes back to the caller, the bus keeps running
                        reply = {"ok": False, "error": f"{type(e).__name__}: {e}"}
                    conn.send_bytes(json.dumps(reply).encode())

        def accept():
            while not self.stopping.is_set():
                try:
                    conn = listener.accept()
                except OSError:
                    return
                threading.Thread(target=client, args=(conn,), daemon=True).start()

        threading.Thread(target=accept, daemon=True).start()


def run(spec: dict, control_path: str) -> None:
    if spec.get("rt_priority"):
        # real servos answer on their own hardware; a real-time emulator models that on a busy host
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(spec["rt_priority"])))
        except (PermissionError, OSError) as e:
            print(f"emulator: SCHED_FIFO refused ({e}); timing will include host load", file=sys.stderr)
    server = EmulatorServer(spec)
    server.serve_control(control_path)
    signal.signal(signal.SIGTERM, lambda *_: server.stopping.set())
    print(json.dumps({"ports": server.ports, "control": control_path}), flush=True)
    server.serve()
