"""`mjx`, imported without mujoco-mjx's "Failed to import warp" lines on stdout.

mujoco-mjx probes its optional MuJoCo Warp backend at import and prints when `warp` is absent;
sim uses the JAX backend only, so those lines are noise in every command. Any other output of the
import is passed through. Modules that need MJX import it from here (`from sim._mjx import mjx`),
so `import sim` and the numpy-only `sim.report` stay free of the jax/MuJoCo import.
"""

import contextlib
import io
import sys

_WARP_PROBE = ("Failed to import warp:", "Failed to import mujoco_warp:")

_out = io.StringIO()
with contextlib.redirect_stdout(_out):
    from mujoco import mjx
_rest = [line for line in _out.getvalue().splitlines() if not line.startswith(_WARP_PROBE)]
if _rest:
    print("\n".join(_rest), file=sys.stdout)

__all__ = ["mjx"]
