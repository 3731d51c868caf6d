"""python -m hw.emulator [--spec JSON] [--control SOCKET]: serve emulated Dynamixel buses on ptys.

Without arguments it serves one ViperX-300s follower and one WidowX-250s leader at 1 Mbps with a
1 ms latency timer, and prints the pty paths to point `hw.record` / `hw.deploy` at.
"""

import argparse
import json
import os
import tempfile

from hw.emulator.process import follower_bus, leader_bus
from hw.emulator.server import run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--spec", help="JSON: {buses: [{name, arm, backend}], baud, latency_ms}")
    ap.add_argument("--control", help="Unix socket path of the control channel")
    args = ap.parse_args()
    spec = json.loads(args.spec) if args.spec else {
        "buses": [follower_bus(), leader_bus()], "baud": 1_000_000, "latency_ms": 1.0}
    control = args.control or os.path.join(tempfile.mkdtemp(prefix="dxl-emu-"), "control.sock")
    run(spec, control)


if __name__ == "__main__":
    main()
