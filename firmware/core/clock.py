"""Time that never wraps, from the board's wrapping ticks (DESIGN.md "Time on the device").

`ticks_us` wraps every 2**30 us (17.9 min) and a tick difference is only valid within half
of that, so no age, timeout or timestamp may be a difference of two ticks taken far
apart. The control loop calls `update` once per period: each step's `dt` is a short,
always-valid difference, and everything longer is built from it: the uptime here (seconds
and microseconds, small ints for 34 years on a 32-bit port) and the saturating ages in
core.safety and core.app.

`age(a, dt)` is the saturating counter those use: it stops at AGE_MAX instead of growing
into a heap-allocated integer, and AGE_MAX is far beyond every timeout in the schema.
"""
from micropython import const

from core.ticks import diff

AGE_MAX = const(0x3FFFFFF)  # 67 s in us: longer than any timeout the config allows


# heap-locked in tests/mp/alloc_cases.py
def age(a, dt):
    a += dt
    return a if a < AGE_MAX else AGE_MAX


class Clock:
    def __init__(self, t):
        self.t = t  # board ticks at the last update
        self.dt = 0  # us since the update before
        # uptime since power-on: the board's ticks start at 0 with it, and the app starts
        # well within their first wrap (boot takes seconds, not 17.9 min)
        self.s = t // 1000000  # whole seconds ...
        self.us = t % 1000000  # ... and microseconds past them

    # heap-locked in tests/mp/alloc_cases.py
    def update(self, t):
        d = diff(t, self.t)
        if d < 0:
            d = 0
        self.t = t
        self.dt = d
        us = self.us + d
        if us >= 1000000:
            self.s += us // 1000000
            us %= 1000000
        self.us = us
        return d

    def at(self, t):
        """(s, us) uptime of tick t, taken since the last update (t may be a little
        before or after it: an IRQ's stamp, a log call mid-step)."""
        us = self.us + diff(t, self.t)
        s = self.s
        while us < 0:
            s -= 1
            us += 1000000
        while us >= 1000000:
            s += 1
            us -= 1000000
        return s, us
