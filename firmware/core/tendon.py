"""Tendon position control: command -> setpoint -> PID -> motor duty (paper, III).

Position x is tendon retraction from the encoder, in encoder counts from home: 0 = fully
extended (the hand is free to close), `stroke` mm = fully retracted (hand open), set per
hand at calibration. Counts are the encoder's own integers: the control step makes no
float (a heap object on the device's port) and loses none of the encoder's resolution;
millimetres come in only through the configuration, converted once. At home the motor is
switched off instead of pressing against the stop.
"""
from micropython import const

from core.pid import PID

HOME_BAND_MM = 0.3  # within this of home with a release target: motor off
DUTY_MAX = const(1000)
SHARE_MAX = const(1000)  # targets are permille of the stroke


class Tendon:
    def __init__(self, counts_per_mm, stroke_mm, rate_hz, kp, ki, kd):
        if stroke_mm <= 0:
            raise ValueError("stroke must be positive (calibrate the hand first)")
        self.counts_per_mm = counts_per_mm
        self.home_band = HOME_BAND_MM * counts_per_mm  # counts (a float, only compared)
        self.set_stroke(stroke_mm)
        # gains per mm (config) -> per count
        self.pid = PID(kp / counts_per_mm, ki / counts_per_mm, kd / counts_per_mm,
                       1.0 / rate_hz, -DUTY_MAX, DUTY_MAX)
        self.target = 0  # counts
        self.x = 0  # counts
        self._zero = 0

    def set_stroke(self, stroke_mm):
        self.stroke = stroke_mm
        self.stroke_counts = round(stroke_mm * self.counts_per_mm)

    def zero_here(self, counts):
        """Calibrate home: the current encoder count is 'fully extended'."""
        self._zero = counts
        self.x = 0
        self.pid.reset(0)

    # heap-locked in tests/mp/alloc_cases.py
    def measure(self, counts):
        self.x = counts - self._zero
        return self.x

    # heap-locked in tests/mp/alloc_cases.py
    def set_share(self, share):
        """Target as permille of the stroke, clamped to 0..1000."""
        if share < 0:
            share = 0
        elif share > SHARE_MAX:
            share = SHARE_MAX
        self.target = share * self.stroke_counts // SHARE_MAX

    # heap-locked in tests/mp/alloc_cases.py
    def step(self, max_duty=DUTY_MAX):
        """One control period; `max_duty` < DUTY_MAX lets safety forbid retraction."""
        if self.target <= 0 and self.x <= self.home_band:
            self.pid.reset(self.x)
            return 0
        return self.pid.step(self.target, self.x, -DUTY_MAX, max_duty)
