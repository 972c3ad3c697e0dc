"""The emulated board's USB serial port, as a pseudo-terminal the host opens with pyserial.

The firmware's serial bytes travel over the lockstep link; this side writes them to the
pty master and reads whatever the host wrote to the slave. Bytes the host has not read
yet stay queued here (USB flow control) up to BACKLOG_MAX, the device's CDC FIFO plus
the host driver's buffer; `room()` tells the board how much more it may send, so a host
that holds the port open without reading fills it and the device's writes must wait or
drop (firmware/drivers/usbtx.py). With no pty (no host), `stop_reading()` plays that host.
"""

from __future__ import annotations

import errno
import os
import termios
import tty

BACKLOG_MAX = 16384  # the device's CDC FIFO and the host's tty and URB buffers
NO_HOST = 0xFFFF  # nobody has the port open: the device's writes go nowhere


class SerialPort:
    def __init__(self, pty: bool = True) -> None:
        self.path: str | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self._backlog = bytearray()
        self.written = 0
        self.reading = True  # pty=False only: False plays a host that stopped reading
        if pty:
            self._master, self._slave = os.openpty()
            tty.setraw(self._slave, termios.TCSANOW)  # no echo, no newline translation
            os.set_blocking(self._master, False)
            self.path = os.ttyname(self._slave)

    def device_wrote(self, data: bytes) -> None:
        self.written += len(data)
        if self._master is None:
            return
        self._backlog.extend(data)
        self._flush()

    def _flush(self) -> None:
        while self._backlog and self._master is not None:
            try:
                n = os.write(self._master, self._backlog[:4096])
            except BlockingIOError:
                return
            except OSError as e:
                if e.errno == errno.EIO:  # no host has the port open
                    self._backlog.clear()
                    return
                raise
            del self._backlog[:n]

    def stop_reading(self, stopped: bool = True) -> None:
        self.reading = not stopped

    def room(self) -> int:
        """Bytes the device may write before its USB FIFO is full."""
        if self._master is None:
            return NO_HOST if self.reading else 0
        self._flush()
        return max(0, BACKLOG_MAX - len(self._backlog))

    def host_wrote(self, limit: int) -> bytes:
        if self._master is None:
            return b""
        self._flush()
        try:
            return os.read(self._master, limit)
        except (BlockingIOError, OSError):
            return b""

    def close(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None
