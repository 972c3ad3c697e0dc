"""The per-frame path up to the classifier allocates nothing (checked with the heap
locked under MicroPython; under CPython the lock is a no-op and only logic runs)."""
from array import array

import micropython

from core import donning, donning_run, intent, myo
from core.features import FrameTD, RawEnvelope, RawTD
from core.ringbuf import SLOT, PayloadRing


def test_irq_copy_decode_envelope_filter_threshold_with_heap_locked():
    ring = PayloadRing(8)
    slot = bytearray(SLOT)
    s1 = array("l", [0] * 8)
    s2 = array("l", [0] * 8)
    env = RawEnvelope(40)
    filt = intent.MedianFilter(25)
    th = intent.Thresholds(600, 600)
    payload = myo.encode_raw([1, -2, 3, -4, 5, -6, 7, -8], [8, 7, 6, 5, 4, 3, 2, 1])
    frames = 0
    cmd = intent.CLOSE
    micropython.heap_lock()
    try:
        for k in range(200):
            ring.put(k & 3, payload, k)
            n = ring.get(slot)
            if myo.decode_raw(slot, n, s1, s2) == myo.OK:
                if env.push(s1):
                    frames += 1
                    filt.push(k % 1001)
                    cmd = th.decide(filt.median2(), cmd)
                if env.push(s2):
                    frames += 1
                    filt.push((7 * k) % 1001)
                    cmd = th.decide(filt.median2(), cmd)
    finally:
        micropython.heap_unlock()
    assert frames == 91  # 400 samples: first frame after 40, then every 4th
    assert env.frame[0] == 20 * 1 + 20 * 8  # |x| summed over the last 40 samples
    assert env.frame[7] == 20 * 8 + 20 * 1


def test_td_features_donning_map_and_cue_procedure_with_heap_locked():
    ring = PayloadRing(8)
    slot = bytearray(SLOT)
    s1 = array("l", [0] * 8)
    s2 = array("l", [0] * 8)
    td = RawTD(24, 2, 8)
    cmap = donning.ChannelMap(3, [200, 300, 256, 256, 512, 128, 256, 700])
    proc = donning_run.Procedure()
    frames = 0
    payload = myo.encode_raw([1, -2, 3, -4, 5, -6, 7, -8], [-8, 7, -6, 5, -4, 3, -2, 1])
    micropython.heap_lock()
    try:
        for k in range(200):
            ring.put(k & 3, payload, k)
            n = ring.get(slot)
            if myo.decode_raw(slot, n, s1, s2) == myo.OK:
                proc.feed(s1, 5000 * k)
                proc.take_cue()
                if td.push(cmap.apply(s1)):
                    frames += 1
                if td.push(cmap.apply(s2)):
                    frames += 1
    finally:
        micropython.heap_unlock()
    assert frames == (400 - 24) // 4 + 1
    assert td.frame[16] > 0  # every sample crosses zero on every channel


def test_frame_td_with_heap_locked():
    f = FrameTD(10)
    v = array("l", [100, 200, 300, 400, 500, 600, 700, 800])
    n = 0
    micropython.heap_lock()
    try:
        for k in range(100):
            v[k & 7] = 100 + k
            if f.push(v):
                n += 1
    finally:
        micropython.heap_unlock()
    assert n == 91
