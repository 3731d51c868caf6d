"""Shared by the hw tests: a fresh bus sample despite a host that starves the emulator for a tick."""

import time

from hw.bus import ReadError, StaleSample


def read_ok(bus, tries=10):
    for _ in range(tries):
        try:
            return bus.read_state()
        except (StaleSample, ReadError):  # a saturated host can starve the emulator for a tick
            time.sleep(0.02)
    raise AssertionError(f"no fresh sample in {tries} tries")
