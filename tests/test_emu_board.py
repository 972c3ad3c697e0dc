"""The emulated board's own share of the firmware's heap (firmware/boards/emu.py and the
emulated `bluetooth` module). They run inside the firmware's interpreter, so what they
allocate per step is garbage the device does not make: on the ESP32-S3 the radio's events
reach the handler in buffers of the stack's own (modbluetooth builds the arguments on the
C stack) and the board layer is C. It made about 450 B a step (make replay's
before-collection peak was 55 KB over the live heap); each collection then came sooner
than on the device, and at the esp32 profile's 96 KiB one could fall inside a step."""

from __future__ import annotations

import os
import struct
import subprocess

from tests.mpcases import MICROPYTHON, ROOT

REPLY = struct.Struct("<BIiBBiHBH")  # the rig's reply head (hil/rig.py)
EVENT = struct.Struct("<IBH")
NOTIFY = 18
SYNCS = 60
WARM = 10

SCRIPT = """
import gc
from boards import emu
b = emu.Board()
bluetooth, ble = b.ble()
seen = bytearray(16)
got = [0, 0]
def irq(event, data):
    if event == {notify}:
        conn, handle, d = data
        seen[:] = d  # the handler copies: what it is given is the stack's buffer
        got[0] += 1
        got[1] = (got[1] * 31 + seen[0] + seen[15] + handle) & 0xFFFF
ble.irq(irq)
t = 0
for i in range({syncs}):
    if i == {warm}:
        gc.collect()
        a = gc.mem_alloc()
    t += 10000
    b.sleep_until(t)
per_sync = (gc.mem_alloc() - a) // {measured}
print("per_sync=%d events=%d check=%d" % (per_sync, got[0], got[1]))
""".replace("{notify}", str(NOTIFY)).replace("{syncs}", str(SYNCS)).replace(
    "{warm}", str(WARM)).replace("{measured}", str(SYNCS - WARM))


def _replies() -> tuple[bytes, int, int]:
    """SYNCS replies, each with one notification due already and one due mid-period,
    then what the handler must have seen: (stream, events delivered, checksum)."""
    out = bytearray()
    check = events = 0
    for i in range(SYNCS):
        t_now = 10000 * (i + 1)
        evs = []
        for k, dt in enumerate((-2000, 4000)):
            payload = bytes((i + k + j) & 0xFF for j in range(16))
            handle = 0x27 + 4 * k
            evs.append((t_now + dt, struct.pack("<HH", 0, handle) + payload))
        out += REPLY.pack(0x52, t_now, 0, 0, 0, 0, 0xFFFF, 12 << 3, len(evs))
        for t_ev, body in evs:
            out += EVENT.pack(t_ev, NOTIFY, len(body)) + body
        out += struct.pack("<H", 0)
        for t_ev, body in evs:
            # delivered: the due one in this sleep, the later one at the next sleep
            if t_ev <= t_now or i < SYNCS - 1:
                events += 1
                check = (check * 31 + body[4] + body[19] + (body[2] | body[3] << 8)) & 0xFFFF
    return bytes(out), events, check


def test_the_emulated_board_and_radio_add_little_garbage_per_step(tmp_path):
    stream, events, check = _replies()
    replies = tmp_path / "replies"
    replies.write_bytes(stream)
    sink = os.open(os.devnull, os.O_WRONLY)
    try:
        with replies.open("rb") as rx:
            env = dict(os.environ, MICROPYPATH=f"{ROOT / 'firmware'}:{ROOT / 'hil' / 'mp'}",
                       ORTHO_EMU_RX="0", ORTHO_EMU_TX=str(sink))
            proc = subprocess.run([str(MICROPYTHON), "-X", "heapsize=192K", "-c", SCRIPT],
                                  stdin=rx, env=env, pass_fds=(sink,), capture_output=True,
                                  text=True, timeout=120)
    finally:
        os.close(sink)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    f = dict(w.split("=") for w in proc.stdout.split())
    assert int(f["events"]) == events and int(f["check"]) == check, (f, events, check)
    # the reply's head tuple (48 B) and little else: the events' bytes, their handler's
    # arguments and the pending list are the board's own, reused
    assert int(f["per_sync"]) <= 64, f
