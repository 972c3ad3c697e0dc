"""The orthosis's drive train, described once: the boards and the emulator's plant read it.

A 6 V, 210:1 micro metal gearmotor (no-load ~72 rpm, stall ~16 N cm at the output) with
a 12 counts-per-revolution magnetic encoder on the motor shaft (both edges of both
channels), a clutch between gearbox and spool (power-to-engage: open without power), and
a 4 mm spool winding the tendon. From these: counts per tendon millimetre, the no-load
tendon speed and the stall force the plant models.
"""
from micropython import const

ENCODER_COUNTS_PER_REV = const(12)  # on the motor shaft, 4x decoded
GEAR_RATIO = const(210)
SPOOL_DIAMETER_MM = 4.0
NO_LOAD_RPM = 71.6  # at the gearbox output, 6 V
STALL_TORQUE_NMM = 160.0  # at the gearbox output, 6 V
TRAVEL_MM = 25.0  # end stop to end stop

_PI = 3.141592653589793
SPOOL_CIRCUMFERENCE_MM = _PI * SPOOL_DIAMETER_MM
COUNTS_PER_MM = ENCODER_COUNTS_PER_REV * GEAR_RATIO / SPOOL_CIRCUMFERENCE_MM  # 200.5
NO_LOAD_MM_S = NO_LOAD_RPM / 60.0 * SPOOL_CIRCUMFERENCE_MM  # 15.0
STALL_FORCE_N = STALL_TORQUE_NMM / (SPOOL_DIAMETER_MM / 2.0)  # 80.0
