"""Protocol 2.0 servo bus emulator on pseudo-terminals, driven through the real dynamixel-sdk.

`EmulatorProcess` starts it in a child process (`python -m hw.emulator`) and `EmulatorClient`
talks to its control channel (faults, write log, registers, joint state).
"""

from hw.emulator.process import EmulatorClient, EmulatorProcess

__all__ = ["EmulatorClient", "EmulatorProcess"]
