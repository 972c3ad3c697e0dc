"""Tendon position control: command -> setpoint -> PID -> motor duty (paper, III).

Position x is millimetres of tendon retraction from the encoder: 0 = fully extended (the
hand is free to close), `stroke` = fully retracted (hand open), set per hand at
calibration. At home the motor is switched off instead of pressing against the stop.
"""
from micropython import const

from core.pid import PID

HOME_BAND_MM = 0.3  # within this of home with a release target: motor off
DUTY_MAX = const(1000)


class Tendon:
    def __init__(self, counts_per_mm, stroke_mm, rate_hz, kp, ki, kd):
        if stroke_mm <= 0:
            raise ValueError("stroke must be positive (calibrate the hand first)")
        self.counts_per_mm = counts_per_mm
        self.stroke = stroke_mm
        self.pid = PID(kp, ki, kd, 1.0 / rate_hz, -DUTY_MAX, DUTY_MAX)
        self.target = 0.0
        self.x = 0.0
        self._zero = 0

    def zero_here(self, counts):
        """Calibrate home: the current encoder count is 'fully extended'."""
        self._zero = counts
        self.x = 0.0
        self.pid.reset(0.0)

    def measure(self, counts):
        self.x = (counts - self._zero) / self.counts_per_mm
        return self.x

    def set_fraction(self, f):
        """Target as a share of the stroke, clamped to 0..1."""
        if f < 0.0:
            f = 0.0
        elif f > 1.0:
            f = 1.0
        self.target = f * self.stroke

    def step(self, max_duty=DUTY_MAX):
        """One control period; `max_duty` < DUTY_MAX lets safety forbid retraction."""
        if self.target <= 0.0 and self.x <= HOME_BAND_MM:
            self.pid.reset(self.x)
            return 0
        u = self.pid.step(self.target, self.x, -DUTY_MAX, max_duty)
        return int(u)
