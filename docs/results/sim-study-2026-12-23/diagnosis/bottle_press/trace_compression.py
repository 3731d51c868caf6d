"""sim.trace with the bottle's running deepest compression recorded per step as well
("info:max_compression", BottlePress.update_task), which sim.trace's INFO_KEYS does not trace for
bottle_press. Same arguments as `python -m sim.trace`; sim/trace.py itself is unchanged.

    PYTHONPATH=$PWD python docs/results/sim-study-2026-12-23/diagnosis/bottle_press/trace_compression.py \
        --runs RUN_A RUN_B --episodes 16 --lead-offset --mode 1 --out DIR
"""
import sim  # noqa: F401,I001  (sets XLA_FLAGS before jax initialises)

from actjax.cli import entry_point
from sim import trace

trace.INFO_KEYS["bottle_press"] = ("max_compression",)

if __name__ == "__main__":
    entry_point(trace.main)
