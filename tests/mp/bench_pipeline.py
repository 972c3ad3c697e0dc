"""Per-operation timings of the firmware inside MicroPython (run by hil/bench.py).

    MICROPYPATH=IMAGE:ROOT/package micropython -X heapsize=192K bench_pipeline.py PAYLOADS ROOT

PAYLOADS (or $BENCH_PAYLOADS) is a file of Myo mode 0x03 notifications, 16 bytes each (two
200 Hz samples of 8 int8), in arrival order. ROOT (or $BENCH_ROOT) is a flash folder whose
package/ holds manifest.json and the model file it lists (forest.bin, or model.mpy),
loaded with core.modelpkg as the device does (the package's feature spec builds the
extractor). Knobs: $BENCH_REPEAT passes over the file for the pipeline figures (best pass
reported, default 3), $BENCH_LIMIT payloads per pass (default all), $BENCH_STEPS counted
control steps per App run (button default 3000; EMG default one per payload left, as at
100 notifications/s and 100 Hz), $BENCH_WARMUP uncounted steps first (default 100),
$BENCH_ALLOC_STEPS steps after them whose allocation is counted, each on a freshly
collected heap (default 100).

Prints one `key=value` line per figure; times are microseconds from time.ticks_us. Only
the measured calls sit between the two ticks; reading the file, filling buffers and
explicit collections happen outside them (collections the calls trigger themselves, when
the heap fills, are inside). If the EMG app refuses the model (it may not fit a small heap
beside the app) the EMG step figures are replaced by `emg_refused=1` and `# ` log lines.
"""
import gc
import os
import sys
import time
from array import array

from fakeboard import FakeBoard

from core import config, donning, featspec, intent, link, modelpkg, myo, telemetry
from core.app import GC_EVERY, MODE_BUTTON, MODE_EMG, App
from core.ringbuf import SLOT
from core.ticks import add
from drivers.usbtx import TxRing

CHUNK = 32  # payloads per timed batch (16 feature frames)
ticks_us = time.ticks_us
ticks_diff = time.ticks_diff


def _arg(i, env):
    if len(sys.argv) > i:
        return sys.argv[i]
    v = os.getenv(env)
    if v is None:
        print("usage: bench_pipeline.py PAYLOADS ROOT (or $BENCH_PAYLOADS, $BENCH_ROOT)")
        sys.exit(2)
    return v


def _int_env(name, default):
    v = os.getenv(name)
    return int(v) if v else default


def emit(key, value):
    if isinstance(value, float):
        print("%s=%.3f" % (key, value))
    else:
        print("%s=%d" % (key, value))


class Payloads:
    """Streams the file into a pool of ring-sized slots, CHUNK at a time."""

    def __init__(self, path, limit):
        self.path = path
        self.limit = limit
        self.slots = [bytearray(SLOT) for _ in range(CHUNK)]
        self.views = [memoryview(s)[:myo.RAW_LEN] for s in self.slots]
        self._f = None
        self._left = 0

    def rewind(self):
        if self._f is not None:
            self._f.close()
        self._f = open(self.path, "rb")
        self._left = self.limit

    def fill(self):
        """Next chunk into self.slots; returns how many payloads it holds (0: end)."""
        n = 0
        while n < CHUNK and self._left != 0:
            if self._f.readinto(self.views[n]) != myo.RAW_LEN:
                self._left = 0
                break
            n += 1
            self._left -= 1
        return n

    def close(self):
        if self._f is not None:
            self._f.close()
            self._f = None


def make_intent(root):
    score, manifest = modelpkg.load(root, myo.EMG_RAW, link.Auth(root).hmac)
    cfg = config.DEFAULTS
    window = intent.window_frames(manifest.get("median_window_s", cfg["median_window_s"]), 50)
    clf = intent.Classifier(score, manifest["open_index"])
    it = intent.Intent(clf, window, manifest.get("l_open", cfg["l_open"]),
                       manifest.get("l_close", cfg["l_close"]))
    return it, manifest


def bench_pipeline(src, root, repeat):
    """Front end per notification (decode, the package's feature extractor on both
    samples), the donning map per notification, and Intent.step (plus its two halves)
    per frame."""
    it, manifest = make_intent(root)
    clf = it.classifier
    spec = manifest["features"]
    nf = manifest["extractor"].n_features
    cmap = donning.ChannelMap(1, [200, 240, 256, 300, 512, 128, 280, 1000])  # not identity
    s1 = array("l", [0] * myo.CHANNELS)
    s2 = array("l", [0] * myo.CHANNELS)
    frames = [array("l", [0] * nf) for _ in range(CHUNK)]  # 2 per payload at most
    ps = array("H", [0] * CHUNK)
    slots = src.slots
    best = None
    alloc = 0
    alloc_frames = 0
    # made once and reset every pass: the 64-bit wrapper's heap has no room to spare for
    # a second set of the costliest extractors' rings beside the model
    fe = manifest.pop("extractor")
    fx = featspec.from_spec(spec, myo.EMG_RAW)
    filt = intent.Intent(clf, it.filter.size, it.thresholds.l_open, it.thresholds.l_close)
    probe = intent.Intent(clf, it.filter.size, it.thresholds.l_open, it.thresholds.l_close)
    for rep in range(repeat):
        fe.reset()
        fx.reset()
        it.reset()
        filt.reset()
        probe.reset()
        t_fe = t_it = t_clf = t_filt = t_map = 0
        n_pay = n_frames = opens = 0
        src.rewind()
        while True:
            n = src.fill()
            if not n:
                break
            # features for this chunk, untimed (a second envelope sees the same stream)
            m = 0
            for i in range(n):
                myo.decode_raw(slots[i], myo.RAW_LEN, s1, s2)
                for s in (s1, s2):
                    if fx.push(s):
                        f = frames[m]
                        for c in range(nf):
                            f[c] = fx.frame[c]
                        m += 1
            gc.collect()
            t0 = ticks_us()
            for i in range(n):
                slot = slots[i]
                if not myo.decode_raw(slot, myo.RAW_LEN, s1, s2):
                    fe.push(s1)
                    fe.push(s2)
            t_fe += ticks_diff(ticks_us(), t0)
            t0 = ticks_us()
            for i in range(n):
                slot = slots[i]
                if not myo.decode_raw(slot, myo.RAW_LEN, s1, s2):
                    cmap.apply(s1)
                    cmap.apply(s2)
            t_map += ticks_diff(ticks_us(), t0)
            n_pay += n
            if not m:
                continue
            gc.collect()
            t0 = ticks_us()
            for i in range(m):
                opens += it.step(frames[i])
            t_it += ticks_diff(ticks_us(), t0)
            if rep == 0:  # bytes each step allocates: one step at a time on a clean heap
                for i in range(m):
                    gc.collect()
                    a0 = gc.mem_alloc()
                    probe.step(frames[i])
                    alloc += gc.mem_alloc() - a0
                alloc_frames += m
            gc.collect()
            t0 = ticks_us()
            for i in range(m):
                ps[i] = clf.p_open(frames[i])
            t_clf += ticks_diff(ticks_us(), t0)
            t0 = ticks_us()
            for i in range(m):
                filt.step_p(ps[i])
            t_filt += ticks_diff(ticks_us(), t0)
            n_frames += m
        if not n_frames:
            raise SystemExit("no feature frames in the payload file")
        for c in range(nf):
            if fe.frame[c] != fx.frame[c]:
                raise SystemExit("front end and feature pass disagree")
        got = (t_fe / n_pay, t_it / n_frames, t_clf / n_frames, t_filt / n_frames,
               t_map / n_pay)
        if best is None:
            best = list(got)
            first = (n_pay, n_frames, opens)
        else:
            best = [min(a, b) for a, b in zip(best, got)]
    src.close()
    emit("payloads", first[0])
    emit("frames", first[1])
    emit("opens", first[2])
    emit("frontend_us_per_payload", best[0])
    emit("intent_us_per_frame", best[1])
    emit("classify_us_per_frame", best[2])
    emit("filter_us_per_frame", best[3])
    emit("donning_map_us_per_payload", best[4])  # includes a second decode_raw
    emit("features", nf)
    emit("intent_alloc_b_per_frame", alloc / alloc_frames if alloc_frames else 0.0)


def bench_framing(repeat):
    """One EMG frame's telemetry: core.telemetry's pack and core.link.Link.send (header,
    CRC-16, COBS) into the USB TX ring the boards write to (drivers.usbtx), per frame."""
    tel = telemetry.Telemetry(200.535, 21894.0)  # the emulated board's mechanics
    ring = TxRing(4096)
    ln = link.Link("usb", ring.put, None, None, True)
    f = array("l", [812, 1040, 96, 4410, 5120, 0, 33, 2600])
    best = best_pack = best_send = None
    for _ in range(max(repeat, 1) * 20):
        gc.collect()
        t0 = ticks_us()
        for i in range(CHUNK):
            ln.send(link.TELEMETRY, tel.pack(20000 * i, i, 512, 1030, 1, 0, 0x10, 2006 + i,
                                             438000, 512 - i, 3, 0, f))
        t1 = ticks_us()
        for i in range(CHUNK):
            rec = tel.pack(20000 * i, i, 512, 1030, 1, 0, 0x10, 2006 + i, 438000, 512 - i, 3,
                           0, f)
        t2 = ticks_us()
        for _ in range(CHUNK):
            ln.send(link.TELEMETRY, rec)
        t3 = ticks_us()
        ring.drop(ring.used())  # what the USB writer takes, outside the timing
        both, pack, send = ticks_diff(t1, t0), ticks_diff(t2, t1), ticks_diff(t3, t2)
        best = both if best is None or both < best else best
        best_pack = pack if best_pack is None or pack < best_pack else best_pack
        best_send = send if best_send is None or send < best_send else best_send
    if ring.dropped:
        raise SystemExit("framing bench: the TX ring overflowed")
    emit("framing_us_per_frame", best / CHUNK)
    emit("telemetry_pack_us", best_pack / CHUNK)
    emit("link_send_us", best_send / CHUNK)


def _fresh_root(root):
    try:
        os.mkdir(root)
    except OSError:
        pass
    try:
        os.remove(root + "/events.log")
    except OSError:
        pass
    return root


def bench_steps(name, board, mode, steps, warmup, src=None, alloc_steps=100):
    """App.step(now) on the fake board; payloads (if any) reach the handler between steps.

    The first `warmup` steps (boot: load cell silent until tared, EMG filter filling) run
    but are not counted. Then `alloc_steps` steps, each on a freshly collected heap: the
    bytes they allocate per step (an event's log line would; they are counted too)."""
    cfg = dict(config.DEFAULTS)
    cfg["mode"] = "emg" if mode == MODE_EMG else "button"
    app = App(board, cfg)
    if app.mode != mode:  # e.g. the model does not fit this heap beside the app
        for line in board.logged("MODEL"):
            print("# " + line)
        emit(name + "_refused", 1)
        return
    board.attach(app)  # the benchmark plays the armband: payloads go to the IRQ handler
    board.record = False  # the fake board keeps no history: its lists would allocate
    app.start()
    app.started = True
    app.housekeeping()
    period = app.period
    total = worst = frame_total = 0
    frame_steps = 0
    gc_total = gcs = 0
    done = -warmup - alloc_steps  # warm-up, then the allocation probe, then timed steps
    n = i = 0
    allocated = alloc_frames = alloc_events = 0
    if src is not None:
        src.rewind()
    while done < steps:
        if src is not None:
            if i == n:
                n = src.fill()
                i = 0
                if not n:
                    break
            board.handler(app.steps % 4, src.views[i])  # IRQ context, outside the timing
            i += 1
        else:
            board.pressed = (app.steps // 100) % 2 == 1  # 1 s held, 1 s released
        now = board.ticks_us()
        frames0 = app.frames
        probe = done >= -alloc_steps and done < 0
        if probe:  # counted, not timed: a clean heap first, so no collection inside
            gc.collect()
            events0 = app.log.pending() + app.log.lost
            a0 = gc.mem_alloc()
            app.step(now)
            allocated += gc.mem_alloc() - a0
            alloc_frames += app.frames - frames0
            alloc_events += app.log.pending() + app.log.lost - events0  # lines allocate
        else:
            t0 = ticks_us()
            app.step(now)
            dt = ticks_diff(ticks_us(), t0)
            if done >= 0:
                total += dt
                if dt > worst:
                    worst = dt
                if app.frames != frames0:
                    frame_total += dt
                    frame_steps += 1
        app.steps += 1
        done += 1
        if app.steps % GC_EVERY == 0 and not probe:
            t0 = ticks_us()
            app.housekeeping()
            if done > 0:
                gc_total += ticks_diff(ticks_us(), t0)
                gcs += 1
        board.sleep_until(add(now, period))
    if src is not None:
        src.close()
    if done <= 0:
        raise SystemExit("%s: no control steps counted (%d warm-up, %d probed)" % (
            name, warmup, alloc_steps))
    emit(name + "_steps", done)
    emit(name + "_step_us", total / done)
    emit(name + "_step_max_us", worst)
    if mode == MODE_EMG:
        emit(name + "_frames", frame_steps)
        emit(name + "_frame_step_us", frame_total / frame_steps if frame_steps else 0.0)
        emit(name + "_alloc_frames", alloc_frames)
    emit(name + "_alloc_b_per_step", allocated / alloc_steps if alloc_steps else 0.0)
    emit(name + "_alloc_events", alloc_events)
    emit(name + "_gc_us", gc_total / gcs if gcs else 0.0)

def main():
    path = _arg(1, "BENCH_PAYLOADS")
    root = _arg(2, "BENCH_ROOT").rstrip("/")
    repeat = _int_env("BENCH_REPEAT", 3)
    limit = _int_env("BENCH_LIMIT", -1)
    src = Payloads(path, limit)
    gc.collect()
    emit("heap", gc.mem_alloc() + gc.mem_free())
    # compiled image in use: .mpy files, or frozen in (named "core/intent.py", no folder)
    f = intent.__file__
    emit("mpy", 1 if f.endswith(".mpy") or not f.startswith("/") else 0)
    bench_pipeline(src, root, repeat)
    gc.collect()
    bench_framing(repeat)
    gc.collect()
    steps = _int_env("BENCH_STEPS", -1)
    warmup = _int_env("BENCH_WARMUP", 100)
    alloc_steps = _int_env("BENCH_ALLOC_STEPS", 100)
    bench_steps("button", FakeBoard(_fresh_root(root + "/nomodel")), MODE_BUTTON,
                steps if steps > 0 else 3000, warmup, None, alloc_steps)
    gc.collect()
    bench_steps("emg", FakeBoard(_fresh_root(root)), MODE_EMG,
                steps if steps > 0 else 1 << 29, warmup, src, alloc_steps)
    print("done=1")


main()
