"""Discrete PID with derivative on measurement, output clamp and conditional integration.

    e_k = r_k - y_k
    u_k = Kp e_k + I_k - Kd (y_k - y_{k-1}) / dt
    I_{k+1} = I_k + Ki e_k dt   only while u_k is not saturated in the direction of e_k

Derivative on measurement keeps setpoint steps (open/close commands) from kicking the
motor; freezing the integral while saturated stops windup against the hand's tone.
"""


class PID:
    def __init__(self, kp, ki, kd, dt, u_min, u_max):
        if dt <= 0 or u_min >= u_max:
            raise ValueError("PID needs dt > 0 and u_min < u_max")
        self.kp = kp
        self.ki = ki
        self.kd = kd
        self.dt = dt
        self.u_min = u_min
        self.u_max = u_max
        self.reset(0.0)

    def reset(self, y):
        self._i = 0.0
        self._y = y

    def step(self, r, y, u_min=None, u_max=None):
        lo = self.u_min if u_min is None else u_min
        hi = self.u_max if u_max is None else u_max
        e = r - y
        u = self.kp * e + self._i - self.kd * (y - self._y) / self.dt
        self._y = y
        if u > hi:
            u = hi
            if e < 0:
                self._i += self.ki * e * self.dt
        elif u < lo:
            u = lo
            if e > 0:
                self._i += self.ki * e * self.dt
        else:
            self._i += self.ki * e * self.dt
        # the integral alone must not hold the output beyond the clamp
        if self._i > hi:
            self._i = hi
        elif self._i < lo:
            self._i = lo
        return u
