"""Status LED states (the board maps each to a colour or blink pattern)."""
from micropython import const

BOOT = const(0)
EMG = const(1)
BUTTON = const(2)
HOST = const(3)
SAFE = const(4)
FAULT_MODEL = const(5)
MONITOR = const(6)
MAINTENANCE = const(7)
