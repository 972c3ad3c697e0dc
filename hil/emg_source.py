"""EMG sources for the emulated armband: replay of recordings at their native rate.

A source yields Myo notifications (time, characteristic index, payload bytes) exactly as
the armband would send them in its EMG mode: mode 0x03 packs two consecutive 200 Hz
samples per notification, round robin over the four EMG characteristics; mode 0x01 sends
one 17-byte envelope frame per notification at 50 Hz.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from host.firmware import use_firmware

use_firmware()
from core import myo  # noqa: E402  (the firmware's own encoder/decoder)


class Replay:
    """Replays `emg` (n x 8) recorded in `emg_mode` at `rate_hz`, starting at `t0_us`."""

    def __init__(self, emg: np.ndarray, rate_hz: float, emg_mode: int, loop: bool = False):
        emg = np.asarray(emg)
        if emg.ndim != 2 or emg.shape[1] != myo.CHANNELS:
            raise ValueError(f"EMG must be n x 8, got {emg.shape}")
        if emg_mode not in (myo.EMG_RAW, myo.EMG_FILTERED):
            raise ValueError(f"unknown EMG mode {emg_mode:#x}")
        self.emg = emg.astype(int)
        self.rate_hz = float(rate_hz)
        self.emg_mode = emg_mode
        self.loop = loop  # start over at the end, for ever (a soak)
        self.t0_us: int | None = None
        self._next: tuple[int, int, int, bytes] | None = None  # sample index, t, char, data
        self._base = (0, 0)  # (sample index, its time): the clock runs from here ...
        self._rate = self.rate_hz  # ... at this rate (rescale() changes it)

    def start(self, t0_us: int, requested_mode: int) -> None:
        """The armband starts streaming at t0_us in the mode the firmware asked for."""
        if requested_mode != self.emg_mode:
            raise ValueError(f"recording is EMG mode {self.emg_mode:#x}, firmware asked for "
                             f"{requested_mode:#x}: a replay cannot change modes")
        self.t0_us = int(t0_us)
        self._base = (0, self.t0_us)
        self._it = self._notifications()
        self._next = next(self._it, None)

    def rescale(self, factor: float) -> None:
        """From the next notification on, the samples come `factor` times as fast (a fault:
        an armband in another mode, a source too fast or too slow)."""
        if self._next is None:
            return
        i, t, _, _ = self._next
        self._base = (i, t)
        self._rate = self.rate_hz * factor
        self._next = (i, t) + self._next[2:]

    def sample_time_us(self, i: int) -> int:
        if self.t0_us is None:
            raise RuntimeError("replay not started")
        i0, t0 = self._base
        return t0 + round((i - i0) * 1e6 / self._rate)

    @property
    def duration_us(self) -> int:
        return self.sample_time_us(len(self.emg))

    def _notifications(self) -> Iterator[tuple[int, int, int, bytes]]:
        rows = self.emg.tolist()
        n = len(rows) - len(rows) % 2
        if self.emg_mode == myo.EMG_RAW:
            payloads = [bytes(myo.encode_raw(rows[i], rows[i + 1])) for i in range(0, n, 2)]
        else:
            payloads = [bytes(myo.encode_filtered(row)) for row in rows]
        per = 2 if self.emg_mode == myo.EMG_RAW else 1
        k = 0
        while True:
            for j, payload in enumerate(payloads):
                i = (k * len(payloads) + j) * per + per - 1
                yield i, self.sample_time_us(i), (j if per == 2 else 0) % 4, payload
            k += 1
            if not self.loop:
                return

    def due(self, t_us: int) -> list[tuple[int, int, bytes]]:
        """Every notification sent at or before t_us not yet taken: (time, char, data)."""
        out = []
        while self._next is not None and self._next[1] <= t_us:
            out.append(self._next[1:])
            self._next = next(self._it, None)
        return out
