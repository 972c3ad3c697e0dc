// The emulator's own C module (not on the device): this thread's CPU time, to the
// microsecond, for the cost model (firmware/boards/emu.py, hil/cost.py).
//
// Linux's /proc/thread-self/schedstat only moves at scheduler ticks (4 ms here), far too
// coarse to charge a control step of tens of microseconds; CLOCK_THREAD_CPUTIME_ID reads
// the running thread's exact runtime. The value wraps at 2**29 us so that it stays a
// small int on a 32-bit port (no allocation per call); callers take differences.
//
// The stall guard. This VM's thread is sometimes held for 0.1 to 30 ms while it counts
// as running: no context switch, no page fault (measured here: about 40 holds of 1 ms or
// more a minute on a busy thread), the host's interrupts or the hypervisor's. Charged at
// the cost model's factor, one such hold became a 2 s control step and a watchdog reset
// in `make soak`. The firmware itself never goes that long without a branch of the VM:
// the VM calls emutime_hook every EMUTIME_EVERY branches (a few microseconds of
// bytecode), so a gap longer than the guard's threshold between two looks at the clock is
// the host's, and thread_cpu_us leaves out what exceeds the threshold: a gap is charged
// the threshold (62 ms on the device at the factor), never nothing. A single C call or
// native routine of the firmware's that long would be charged only that much: kinder than
// the board, so the guard is armed only once the control loop runs (gc.collect of the
// 192 KiB heap takes ~0.1 ms here, the forest's viper walk ~1 us) and stalls() counts
// every gap, which the soak reports and limits (a firmware path would recur every step).
#include <time.h>

#include "py/runtime.h"

unsigned int emutime_countdown = EMUTIME_EVERY;

static uint64_t guard_ns;  // 0: the guard is off
static uint64_t last_ns;  // the clock at the last look
static uint64_t stalled_ns;  // left out so far
static mp_uint_t stalls;

static uint64_t cpu_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
    return (uint64_t)ts.tv_sec * 1000000000u + (uint64_t)ts.tv_nsec;
}

static uint64_t look(void) {
    uint64_t t = cpu_ns();
    if (guard_ns && t - last_ns > guard_ns) {
        stalled_ns += t - last_ns - guard_ns;  // the threshold itself stays charged
        stalls++;
    }
    last_ns = t;
    return t;
}

void emutime_hook(void) {
    emutime_countdown = EMUTIME_EVERY;
    if (guard_ns) {
        look();
    }
}

static mp_obj_t emutime_thread_cpu_us(void) {
    uint64_t us = (look() - stalled_ns) / 1000u;
    return MP_OBJ_NEW_SMALL_INT((mp_int_t)(us & 0x1FFFFFFFu));
}
static MP_DEFINE_CONST_FUN_OBJ_0(emutime_thread_cpu_us_obj, emutime_thread_cpu_us);

// guard(threshold_us): arm the stall guard (0: off)
static mp_obj_t emutime_guard(mp_obj_t threshold_us) {
    mp_int_t us = mp_obj_get_int(threshold_us);
    last_ns = cpu_ns();
    guard_ns = us > 0 ? (uint64_t)us * 1000u : 0;
    return mp_const_none;
}
static MP_DEFINE_CONST_FUN_OBJ_1(emutime_guard_obj, emutime_guard);

// stalls(): (how many gaps, ms left out in all)
static mp_obj_t emutime_stalls(void) {
    mp_obj_t items[2] = {
        MP_OBJ_NEW_SMALL_INT((mp_int_t)stalls),
        MP_OBJ_NEW_SMALL_INT((mp_int_t)(stalled_ns / 1000000u)),
    };
    return mp_obj_new_tuple(2, items);
}
static MP_DEFINE_CONST_FUN_OBJ_0(emutime_stalls_obj, emutime_stalls);

static const mp_rom_map_elem_t emutime_globals_table[] = {
    { MP_ROM_QSTR(MP_QSTR___name__), MP_ROM_QSTR(MP_QSTR_emutime) },
    { MP_ROM_QSTR(MP_QSTR_thread_cpu_us), MP_ROM_PTR(&emutime_thread_cpu_us_obj) },
    { MP_ROM_QSTR(MP_QSTR_guard), MP_ROM_PTR(&emutime_guard_obj) },
    { MP_ROM_QSTR(MP_QSTR_stalls), MP_ROM_PTR(&emutime_stalls_obj) },
};
static MP_DEFINE_CONST_DICT(emutime_globals, emutime_globals_table);

const mp_obj_module_t emutime_module = {
    .base = { &mp_type_module },
    .globals = (mp_obj_dict_t *)&emutime_globals,
};

MP_REGISTER_MODULE(MP_QSTR_emutime, emutime_module);
