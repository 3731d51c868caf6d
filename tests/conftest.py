"""Root test configuration.

Importing `sim` first sets `XLA_FLAGS=--xla_cpu_use_fusion_emitters=false` (unless the user set
XLA_FLAGS) before any test module initialises jax: MJX runs ~10x slower on the CPU without it.
"""

import sim  # noqa: F401
