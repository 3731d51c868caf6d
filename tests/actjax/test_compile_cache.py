"""actjax.compile_cache: the entry points' persistent compilation cache."""

import os
import subprocess
import sys

PROGRAM = """
import jax, jax.numpy as jnp
from actjax import compile_cache
hits = []
jax.monitoring.register_event_listener(lambda name, **kw: hits.append(name) if "cache_hits" in name else None)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)  # cache even a tiny program
print("folder", compile_cache.enable())
print(float(jax.jit(lambda x: jnp.sin(x) @ x.T)(jnp.ones((64, 64))).sum()))
print("hits", len(hits))
"""


def _run(env_value):
    env = {**os.environ, "ACTJAX_COMPILATION_CACHE": env_value, "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", PROGRAM], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_a_second_run_loads_the_program_from_the_cache(tmp_path):
    cache = tmp_path / "jax-cache"
    first = _run(str(cache))
    assert f"folder {cache}" in first and "hits 0" in first
    assert any(cache.iterdir()), "nothing was written to the cache folder"
    second = _run(str(cache))
    assert int(second.split("hits ")[1]) >= 1, second


def test_an_empty_setting_switches_it_off(tmp_path):
    assert "folder None" in _run("")
