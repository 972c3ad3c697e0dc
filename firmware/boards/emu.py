"""Emulated board: the firmware's side of the lockstep link to hil/ (see
docs/board-interface.md). The emulator owns time; this board only moves forward in
sleep_until, by sending one sync and blocking for one reply.
"""
import os
import struct

from micropython import const

from drivers.hx711 import HX711

_SYNC = const(0x53)
_REPLY = const(0x52)
_MASK = const(0x3FFFFFFF)
_HALF = const(0x20000000)
_REPLY_HEAD = "<BQiBBiH"
_REPLY_HEAD_LEN = const(21)
_TEL_MAX = const(8192)
_TEL_START = const(15)  # sync header (13 bytes) + u16 record count


class _Dout:
    """HX711 DOUT as the chip drives it: low while a conversion waits, then its bits
    MSB first, one per SCK rising edge."""

    def __init__(self):
        self.word = 0
        self.bit = -1  # -1: nothing to shift out
        self.stuck = False

    def value(self, v=None):
        if self.stuck or self.bit < 0:
            return 1
        if self.bit == 0:
            return 0  # ready, before the first clock
        if self.bit > 24:
            return 1
        return (self.word >> (24 - self.bit)) & 1


class _Sck:
    def __init__(self, dout):
        self._dout = dout
        self._level = 0

    def value(self, v=None):
        if v is None:
            return self._level
        if v and not self._level and self._dout.bit >= 0:
            self._dout.bit += 1
            if self._dout.bit > 24:  # gain pulses: conversion consumed
                self._dout.bit = -1
        self._level = 1 if v else 0


class Board:
    PROFILE = os.getenv("ORTHO_PROFILE") or "esp32s3"
    ROOT = "."
    COUNTS_PER_MM = 200.0

    def __init__(self):
        rx = os.getenv("ORTHO_EMU_RX")
        tx = os.getenv("ORTHO_EMU_TX")
        if rx is None or tx is None:
            raise SystemExit("emulated board needs ORTHO_EMU_RX/TX (run it from hil/)")
        self._rx = open("/dev/fd/" + rx, "rb")
        self._tx = open("/dev/fd/" + tx, "wb")
        self._t = 0
        self._duty = 0
        self._led = 0
        self._myo_mode = 0
        self._handler = None
        self._enc = 0
        self._button = 0
        self._head = bytearray(_REPLY_HEAD_LEN)
        self._body = bytearray(4096)
        self._tel = bytearray(_TEL_MAX)
        self._tel_len = _TEL_START
        self._tel_n = 0
        self._dout = _Dout()
        self.loadcell = HX711(self._dout, _Sck(self._dout))

    # clock -------------------------------------------------------------------------

    def ticks_us(self):
        return self._t & _MASK

    def sleep_until(self, t):
        d = ((t - (self._t & _MASK) + _HALF) & _MASK) - _HALF
        self._sync(self._t + (d if d > 0 else 0))

    # actuators and sensors ------------------------------------------------------------

    def motor(self, duty):
        self._duty = duty

    def encoder(self):
        return self._enc

    def button(self):
        return bool(self._button)

    def led(self, state):
        self._led = state

    def myo_start(self, mode, handler):
        self._myo_mode = mode
        self._handler = handler

    def telemetry(self, rec):
        n = len(rec)
        if self._tel_len + 1 + n > _TEL_MAX:
            return  # link saturated: drop, as a real radio would
        self._tel[self._tel_len] = n
        self._tel[self._tel_len + 1:self._tel_len + 1 + n] = rec
        self._tel_len += 1 + n
        self._tel_n += 1

    def console(self, line):
        print(line)

    # link ----------------------------------------------------------------------------

    def _sync(self, t_wake):
        # one write per sync: header and queued telemetry share the preallocated buffer
        struct.pack_into("<BQhBBH", self._tel, 0, _SYNC, t_wake, self._duty, self._led,
                         self._myo_mode, self._tel_n)
        self._tx.write(memoryview(self._tel)[:self._tel_len])  # FileIO: unbuffered
        self._tel_len = _TEL_START
        self._tel_n = 0
        self._read_into(self._head, _REPLY_HEAD_LEN)
        tag, t_now, enc, button, hx_flags, hx_value, n_notif = struct.unpack(
            _REPLY_HEAD, self._head)
        if tag != _REPLY:
            raise SystemExit("emulator link out of step")
        self._enc = enc
        self._button = button
        self._dout.stuck = bool(hx_flags & 2)
        if hx_flags & 1:
            self._dout.word = hx_value & 0xFFFFFF
            self._dout.bit = 0
        body = self._body
        for _ in range(n_notif):
            self._read_into(body, 10)
            t_arr, char, n = struct.unpack_from("<QBB", body)
            self._read_into(body, n)
            self._t = t_arr  # the IRQ fires at the notification's own time
            if self._handler is not None:
                self._handler(char, memoryview(body)[:n])
        self._t = t_now

    def _read_into(self, buf, n):
        mv = memoryview(buf)
        got = 0
        while got < n:
            k = self._rx.readinto(mv[got:n])
            if not k:
                raise SystemExit(0)  # the emulator powered the board off
            got += k
