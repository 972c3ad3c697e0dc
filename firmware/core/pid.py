"""Discrete PID with derivative on measurement, output clamp and conditional integration.

    e_k = r_k - y_k
    u_k = Kp e_k + I_k - Kd (y_k - y_{k-1}) / dt
    I_{k+1} = I_k + Ki e_k dt   only while u_k is not saturated in the direction of e_k

Derivative on measurement keeps setpoint steps (open/close commands) from kicking the
motor; freezing the integral while saturated stops windup against the hand's tone.

Integers throughout (a float is a heap object on the device's port): r and y are integers
(core.tendon: encoder counts), u is returned in whole output units (permille of duty,
truncated towards zero like int()), and the terms are summed in fixed point, ONE units
per output unit. The gains are given as floats per input unit and scaled once, here:
Kp, Ki dt and Kd / dt (dt is the fixed control period). At the tendon's gains and travel
every term stays a small int (below 2**30), so a step allocates nothing.
"""
from micropython import const

ONE = const(16384)  # fixed-point units per output unit (2**14)


class PID:
    def __init__(self, kp, ki, kd, dt, u_min, u_max):
        if dt <= 0 or u_min >= u_max:
            raise ValueError("PID needs dt > 0 and u_min < u_max")
        self.kp = round(kp * ONE)
        self.ki_dt = round(ki * dt * ONE)  # the integral's growth per period and unit of e
        self.kd_dt = round(kd / dt * ONE)
        self.u_min = u_min
        self.u_max = u_max
        self.reset(0)

    def reset(self, y):
        self._i = 0
        self._y = y

    # heap-locked in tests/mp/alloc_cases.py
    def step(self, r, y, u_min=None, u_max=None):
        lo = (self.u_min if u_min is None else u_min) * ONE
        hi = (self.u_max if u_max is None else u_max) * ONE
        e = r - y
        u = self.kp * e + self._i - self.kd_dt * (y - self._y)
        self._y = y
        if u > hi:
            u = hi
            if e < 0:
                self._i += self.ki_dt * e
        elif u < lo:
            u = lo
            if e > 0:
                self._i += self.ki_dt * e
        else:
            self._i += self.ki_dt * e
        # the integral alone must not hold the output beyond the clamp
        if self._i > hi:
            self._i = hi
        elif self._i < lo:
            self._i = lo
        return u // ONE if u >= 0 else -(-u // ONE)
