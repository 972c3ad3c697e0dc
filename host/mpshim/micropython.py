"""CPython stand-in for MicroPython's `micropython` module.

Firmware modules say `from micropython import const` as on the device; the host puts this
folder on sys.path so the very same files import under CPython.
"""


def const(value):
    return value


def native(func):
    return func


def viper(func):
    return func


def mem_peak() -> int:
    return 0


def heap_lock() -> int:
    return 0


def heap_unlock() -> int:
    return 0
