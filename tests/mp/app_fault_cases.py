"""core.app's fault paths that no other case took (issue 14): a tare from a frozen ADC, a
dead status LED, an exception while the clutch is already due to open, a log that raises
inside fail(), the scheduler's overrun and slow-step accounting, maintenance without the
watchdog, the REPL hand-over, the BLE server's poll. Under CPython and MicroPython."""
from fakeboard import FakeBoard, cfg, fresh

from core import faults, release
from core.app import MODE_MAINTENANCE, App


def _pressed_run(name, **kw):
    b = FakeBoard(fresh(name))
    app = App(b, cfg(mode="button", **kw))
    app.run(until=100)
    b.pressed = True
    app.run(until=150)
    return b, app


def test_a_tare_of_identical_conversions_latches_stuck_and_never_actuates():
    b = FakeBoard(fresh("taresame"))
    b.loadcell.noise = 0  # DOUT frozen since power-on: every conversion the same
    app = App(b, cfg(mode="button"))
    app.run(until=100)
    assert len(app._tare) == app.cfg["tare_samples"]
    assert app.safety.active & faults.LOADCELL_STUCK and b.logged("TARE offset=")
    b.pressed = True
    app.run(until=300)
    assert max(b.duties) <= 0 and b.x == 0.0
    # the same board with its noise: tared, no fault, the press retracts
    b2 = FakeBoard(fresh("tarenoise"))
    app2 = App(b2, cfg(mode="button"))
    app2.run(until=100)
    assert not app2.safety.active & faults.LOADCELL_STUCK
    b2.pressed = True
    app2.run(until=150)
    assert b2.x > 1.0


def test_a_dead_status_led_never_stops_control():
    b, app = _pressed_run("deadled")

    def broken(state):
        raise OSError(5)

    b.led = broken
    b.loadcell.value = 0x7FFFFF  # a range fault: the LED is told SAFE, and fails
    app.run(until=151)
    assert app.safety.active & faults.LOADCELL_RANGE and b.duty < 0
    b.loadcell.value = None
    app.run(until=400)  # the release ran, the fault cleared: the LED again, failing again
    assert not app.safety.active & faults.LOADCELL_RANGE and b.x < 0.5


def test_an_exception_when_the_release_already_dropped_opens_the_clutch():
    b, app = _pressed_run("faildrop")
    assert b.engaged and app.clutch
    app.safety.latch(faults.STALL)  # already safe: fail() does not restart the release
    app.release.state = release.DROPPED
    app.fail(ValueError("late"))
    assert b.duty == 0 and not b.engaged and not app.clutch and app._rehome
    app.log.flush()
    assert app.safety.active & faults.EXCEPTION and b.logged("ValueError") and b.logged("late")


def test_fail_survives_a_log_that_raises():
    b, app = _pressed_run("faillog")

    def full(*args, **kw):
        raise MemoryError("log")

    app.log.event = full
    app.fail(RuntimeError("step"))  # must not raise
    assert b.duty == -app.cfg["release_duty"] and app.duty == b.duty
    assert app.safety.active & faults.EXCEPTION
    assert app._active_prev & faults.EXCEPTION  # marked before the log call that failed


def test_a_late_period_is_an_overrun_and_a_long_step_a_slow_one():
    b = FakeBoard(fresh("overrun"))
    app = App(b, cfg(mode="button"))
    app.run(until=50)
    assert (app.overruns, app.slow_steps) == (0, 0) and not app.info & faults.OVERRUN
    real = b.motor

    def slow_motor(duty):  # one step whose work takes 25 ms of the board's clock
        b.t += 25000
        b.motor = real
        real(duty)

    b.motor = slow_motor
    app.run(until=60)
    assert app.slow_steps == 1 and app.worst_us >= 25000
    assert b.logged("OVERRUN step 51 took")
    assert app.overruns == 1 and app.info & faults.OVERRUN  # the next period was missed
    assert app.steps == 60


def test_maintenance_runs_without_the_watchdog_and_hands_over_the_repl():
    b = FakeBoard(fresh("maint"))
    b.pressed = True  # held at power-on
    app = App(b, cfg(mode="button"))
    app.run(until=20)
    assert app.mode == MODE_MAINTENANCE and b.wdt_ms == 0 and max(b.duties) == 0
    b.hooks.append((b.t + 50000, lambda: setattr(app, "repl_requested", True)))
    app.run(until=1000)
    assert app.steps < 40 and getattr(b, "repl_given", False)
    b2 = FakeBoard(fresh("wdt"))
    app2 = App(b2, cfg(mode="button", watchdog_ms=700))
    app2.run(until=5)
    assert b2.wdt_ms == 700 and b2.feeds == 5


class _Server:
    secure = False

    def __init__(self):
        self.polls = 0

    def poll(self):
        self.polls += 1


def test_each_step_polls_the_ble_server():
    b = FakeBoard(fresh("blepoll"))
    app = App(b, cfg(mode="button"))
    app.ble_server = _Server()
    app.run(until=7)
    assert app.ble_server.polls == 7


def test_health_record_lists_the_counters():
    b = FakeBoard(fresh("health"))
    app = App(b, cfg(mode="button"))
    app.run(until=3)
    app._health()
    app.log.flush()
    line = b.logged("HEALTH")[-1]
    assert "steps=3 frames=0" in line and "overruns=0 bad=0 log_lost=0" in line


def test_a_non_numeric_conversion_during_the_tare_is_not_averaged_in():
    b = FakeBoard(fresh("tarejunk"))
    app = App(b, cfg(mode="button", home_at_boot=False))
    b.loadcell.value = "junk"
    app.run(until=20)
    assert app._tare == [] and app.offset == 0
    b.loadcell.value = 5000  # numbers again: the tare is taken from them alone
    app.run(until=20 + app.cfg["tare_samples"])
    assert app._tare == [5000] * app.cfg["tare_samples"] and app.offset == 5000


def test_a_loop_asked_for_no_steps_runs_none():
    b = FakeBoard(fresh("nosteps"))
    app = App(b, cfg(mode="button"))
    app.run(until=0)
    assert app.steps == 0 and app.started and list(b.duties) == [0]  # start: motor off
    assert b.logged(" STOP steps=0")


def test_a_slow_collection_is_the_collections_worst_not_a_slow_step():
    import core.app as app_module

    b = FakeBoard(fresh("slowgc"))
    app = App(b, cfg(mode="button"))
    app.run(until=99)
    real = app_module.gc

    class SlowGc:  # step 100 collects garbage, and the collection takes 25 ms
        took = 25000

        def collect(self):
            b.t += self.took
            real.collect()

        def mem_alloc(self):
            return real.mem_alloc() if hasattr(real, "mem_alloc") else 0  # CPython: none

    app_module.gc = SlowGc()
    try:
        app.run(until=101)
        assert app.worst_gc_us >= 25000 and app.worst_us < 25000
        assert app.slow_steps == 0  # a collection's pause is not a slow step
        assert app.long_gcs == 0  # not over three periods
        SlowGc.took = 35000  # step 200's: counted (the one run() starts with is no period)
        app.run(until=201)
    finally:
        app_module.gc = real
    assert app.long_gcs == 1 and app.worst_gc_us >= 35000
    assert app.slow_steps == 0, app.slow_steps


def test_the_heap_figures_are_read_beside_one_collection_in_ten_never_with_one():
    """gc.mem_alloc walks the whole allocation table: twice beside every collection, it
    made each collection's period 7 ms longer on the ESP32-S3 by the cost model. Read
    around the loop's first collection, then one in 5 to 14, never at a fixed stride."""
    import core.app as app_module
    from core.app import GC_EVERY, HEAP_STATS_MIN, HEAP_STATS_SPREAD

    b = FakeBoard(fresh("heapstats"))
    b.record = False
    app = App(b, cfg(mode="button"))
    app.run(until=1)
    app.heap_hw = app.heap_peak = 0  # the real collector's figures, before the counting one
    real = app_module.gc
    marks = []

    class CountingGc:
        def collect(self):
            marks.append((app.steps, "gc"))
            real.collect()

        def mem_alloc(self):
            marks.append((app.steps, "read"))
            return 40000 + len(marks)

    app_module.gc = CountingGc()
    try:
        app.run(until=60 * GC_EVERY + 5)
    finally:
        app_module.gc = real
    assert marks[:3] == [(1, "read"), (1, "gc"), (1, "read")], marks  # run(): before the loop
    gcs = [n for n, k in marks[3:] if k == "gc"]
    reads = [n for n, k in marks[3:] if k == "read"]
    assert len(gcs) == 60 and not set(gcs) & set(reads), marks
    around = reads[0::2]  # the period before a collection, then the second after it
    assert [r + 3 for r in around] == reads[1::2] and all(r + 1 in gcs for r in around)
    assert around[0] + 1 == gcs[0], (around, gcs)
    strides = [(b2 - a2) // GC_EVERY for a2, b2 in zip(around, around[1:])]
    assert all(HEAP_STATS_MIN <= k < HEAP_STATS_MIN + HEAP_STATS_SPREAD for k in strides)
    assert len(set(strides)) > 1 and 4 <= len(around) <= 12, strides
    last = max(i for i, m in enumerate(marks) if m[1] == "read") + 1  # what it returned
    assert app.heap_live == app.heap_peak == 40000 + last
    assert app.heap_hw == 40000 + last - 2  # the read before that collection


def test_a_reading_the_next_collection_overtook_is_made_after_it():
    """REVIEW helper-26: a collection chosen for a reading that waited 98 periods for the
    flash has the next one due at once; its second period after never came, and with it
    every later reading (the heap's figures frozen for the rest of the run)."""
    import core.app as app_module

    b = FakeBoard(fresh("heapovertaken"))
    b.record = False
    app = App(b, cfg(mode="button"))
    app.run(until=1)
    real = app_module.gc
    reads = []

    class CountingGc:
        def collect(self):
            real.collect()

        def mem_alloc(self):
            reads.append(app.steps)
            return 40000

    step = app.step

    def overtaking_step(now):
        if app.steps == 150:  # the collection chosen, and overtaken before its reading
            app._heap_at = app._collections - 1
        step(now)

    app.step = overtaking_step
    app_module.gc = CountingGc()
    try:
        app.run(until=2000)
    finally:
        app_module.gc = real
    assert len([r for r in reads if r > 150]) >= 2, reads


def test_a_slow_step_that_also_collects_is_a_slow_step():
    b = FakeBoard(fresh("slowstepgc"))
    app = App(b, cfg(mode="button"))
    app.run(until=99)
    real = b.motor

    def slow_motor(duty):  # step 100 collects garbage, and its own work takes 25 ms
        b.t += 25000
        b.motor = real
        real(duty)

    b.motor = slow_motor
    app.run(until=101)
    assert app.worst_us >= 25000 and app.worst_gc_us < 25000
    assert app.slow_steps == 1  # the collection cannot hide the step's own lateness


def test_a_collecting_period_too_long_in_all_is_counted_though_neither_part_is():
    """REVIEW helper-25 F4: 8 ms of work and a 25 ms collection are a 33 ms period,
    neither a slow step nor a long collection on its own."""
    import core.app as app_module

    b = FakeBoard(fresh("longperiod"))
    app = App(b, cfg(mode="button"))
    app.run(until=99)
    real_gc, real_motor = app_module.gc, b.motor

    class SlowGc:
        def collect(self):
            b.t += 25000
            real_gc.collect()

        def mem_alloc(self):
            return 0

    def slow_motor(duty):
        b.t += 8000
        b.motor = real_motor
        real_motor(duty)

    app_module.gc, b.motor = SlowGc(), slow_motor
    try:
        app.run(until=100)
    finally:
        app_module.gc = real_gc
    assert app.slow_steps == 0 and app.worst_gc_us < 30000
    assert app.long_gcs == 1


def test_a_sleep_that_wakes_early_runs_no_step_before_the_period():
    b = FakeBoard(fresh("earlywake"))
    app = App(b, cfg(mode="button"))
    app.run(until=10)
    real = b.sleep_until
    woke = []

    def early(t):  # an IRQ ends the sleep half a period too soon, once
        b.sleep_until = real
        woke.append(t)
        real(t - app.period // 2)

    b.sleep_until = early
    t0 = b.t
    app.run(until=12)
    assert woke and app.steps == 12 and app.overruns == 0
    assert b.t - t0 == 2 * app.period  # the early wake-up did not start a step early
