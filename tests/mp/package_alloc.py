"""The shipped model package's per-frame path in the device's MicroPython, heap locked
(run by tests/test_export_alloc.py).

    MICROPYPATH=IMAGE:.frozen micropython -X heapsize=192K package_alloc.py ROOT FRAMES

ROOT is a flash folder whose package/ holds what the export shipped, signed with ROOT's
device key; FRAMES a file of feature frames, one line of comma-separated ints each. The
package is loaded by core.modelpkg and wrapped in core.intent as core.app.App._load_model
does. Every frame is
stepped once with collections off, its allocation counted, then again with
micropython.heap_lock(), under which any allocation raises MemoryError.
Prints `backend=`, `frames=`, `alloc_b_per_frame=`, `locked=ok` (or `locked=MemoryError`
and the frame it raised at) and `p_open=` the permille of every frame, comma-separated.
"""
import gc
import json
import sys
from array import array

import micropython

from core import intent, link, modelpkg


def main(root, frames_path):
    with open(root + "/package/manifest.json") as f:
        spec = json.load(f)["features"]
    score, manifest = modelpkg.load(root, spec["emg_mode"], link.Auth(root).hmac,
                                    spec.get("envelope_window"))
    window = intent.window_frames(manifest["median_window_s"], modelpkg.FRAME_HZ)
    it = intent.Intent(intent.Classifier(score, manifest["open_index"]), window,
                       manifest["l_open"], manifest["l_close"])
    rows = []
    with open(frames_path) as f:
        for line in f:
            rows.append(array("l", [int(v) for v in line.split(",")]))  # as RawEnvelope.frame
    n = len(rows)
    p = array("H", [0] * n)
    gc.collect()
    gc.disable()
    a = gc.mem_alloc()
    for k in range(n):
        it.step(rows[k])
    alloc = (gc.mem_alloc() - a) // n
    gc.enable()
    gc.collect()
    it.reset()
    at = -1
    micropython.heap_lock()
    try:
        for k in range(n):
            at = k
            it.step(rows[k])
            p[k] = it.p_open
        at = -1
    except MemoryError:
        pass
    finally:
        micropython.heap_unlock()
    print("backend=%s" % manifest["backend"])
    print("frames=%d" % n)
    print("alloc_b_per_frame=%d" % alloc)
    print("locked=ok" if at < 0 else "locked=MemoryError at frame %d" % at)
    print("p_open=" + ",".join(str(v) for v in p))


main(sys.argv[1], sys.argv[2])
