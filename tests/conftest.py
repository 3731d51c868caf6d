"""Root test configuration.

Importing `sim` first sets `XLA_FLAGS=--xla_cpu_use_fusion_emitters=false` (unless the user set
XLA_FLAGS) before any test module initialises jax: MJX runs ~10x slower on the CPU without it.

Each test process (each pytest-xdist worker) keeps one persistent compilation cache in a folder
of its own, for its own compiles and for the `python -m ...` commands the tests start: a command
then loads what the tests compiled in-process (the SIGKILL tests' train steps) instead of
compiling it again, no test reads or writes the user's ~/.cache, and no two workers share a
folder (jax writes cache entries without a lock, so a shared one could be read half-written).
"""

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import jax  # importing jax reads no XLA_FLAGS yet: its backend starts at the first computation
import pytest

import sim  # noqa: F401  (sets XLA_FLAGS before any test runs a jax computation)
from actjax import compile_cache

# The suite compiles far more than it computes: LLVM at -O0 halves XLA:CPU's compile time (a tiny
# train step 13 -> 7 s, the study chain of tests/sim/test_experiment.py 173 -> 121 s on a 2-core
# EPYC) for kernels that tiny configs barely feel. The commands the tests start inherit it.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level=0".strip()

_CACHE = pytest.StashKey[Path]()


def pytest_configure(config):
    folder = Path(tempfile.mkdtemp(prefix="actjax-tests-jax-cache-"))
    config.add_cleanup(lambda: shutil.rmtree(folder, ignore_errors=True))
    config.stash[_CACHE] = folder
    jax.config.update("jax_compilation_cache_dir", str(folder))  # before the first compile
    os.environ[compile_cache.ENV] = str(folder)  # what entry_point uses in the commands started


@pytest.fixture(scope="session")
def jax_cache(pytestconfig) -> Path:
    """This test process's persistent compilation cache folder (see above), for the commands a
    test starts with its own environment (JAX_COMPILATION_CACHE_DIR)."""
    return pytestconfig.stash[_CACHE]


def _can_write(folder: Path) -> bool:
    probe = folder / ".probe"
    try:
        probe.write_bytes(b"")
    except OSError:
        return False
    probe.unlink()
    return True


@pytest.fixture
def read_only():
    """read_only(folder): make a folder tree unwritable for this test, also when the tests run as
    root (who ignores permission bits: then `chattr +i`); skips where neither works."""
    made: list[Path] = []

    def make(folder) -> Path:
        folder = Path(folder)
        made.append(folder)
        subprocess.run(["chmod", "-R", "a-w", str(folder)], check=True)
        if _can_write(folder):
            subprocess.run(["chattr", "-R", "+i", str(folder)], capture_output=True)
            if _can_write(folder):
                pytest.skip("cannot make a read-only folder here (root without chattr)")
        return folder

    yield make
    for folder in made:
        subprocess.run(["chattr", "-R", "-i", str(folder)], capture_output=True)
        subprocess.run(["chmod", "-R", "u+w", str(folder)], check=True)


# Test files that share the session's compiled demo rollouts (tests/sim/conftest.py `demos`,
# about 40 s of XLA:CPU compile per task): with `pytest -n 2 --dist loadgroup` they run in one
# worker, so no task's demo program is compiled twice.
_DEMO_FILES = {"test_board_wipe.py", "test_bottle_press.py", "test_cue.py", "test_eval.py",
               "test_foam_stop.py", "test_options.py", "test_plug_insert.py", "test_sim_record.py"}


def pytest_collection_modifyitems(config, items):
    """One xdist group per test file (its module-scoped fixtures then run once), and one for the
    files above. Compiling is mostly one thread, so two workers nearly halve the suite on 2 cores;
    without -n the marks do nothing."""
    for item in items:
        name = item.path.name
        group = "sim-demos" if name in _DEMO_FILES else str(item.path.relative_to(config.rootpath))
        item.add_marker(pytest.mark.xdist_group(group))
