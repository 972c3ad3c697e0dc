// The emulator's own C module (not on the device): this thread's CPU time, to the
// microsecond, for the cost model (firmware/boards/emu.py, hil/cost.py).
//
// Linux's /proc/thread-self/schedstat only moves at scheduler ticks (4 ms here), far too
// coarse to charge a control step of tens of microseconds; CLOCK_THREAD_CPUTIME_ID reads
// the running thread's exact runtime. The value wraps at 2**29 us so that it stays a
// small int on a 32-bit port (no allocation per call); callers take differences.
//
// The stall guard. This VM's thread is sometimes held while it counts as running: no
// context switch, no page fault, the host's interrupts or the hypervisor's. Measured here
// (the soak's gap histogram, gaps()): most holds last 50 to 250 us, a few up to 30 ms, one
// or two a second. Charged at the cost model's factor a 0.1 ms hold is a 6 ms control step
// (0.3 % of the soak's periods ran late on them) and a long one a watchdog reset. The
// firmware's own work never goes long without a look at the clock: the VM looks every
// EMUTIME_EVERY branches and the collector every EMUTIME_EVERY heap words or blocks
// (emutime_hook.h), so the gaps between looks are a few microseconds (99.9 % under 16 us
// in the soak), and a gap longer than the guard's threshold is the host's. Such a gap is
// charged what the firmware's part of it was likely to be, not its length: the
// length-biased mean of the recent ordinary gaps, sum(g^2) / sum(g) (a hold falls into a
// gap with a chance in proportion to the gap's length). A single C call or native routine
// of the firmware's longer than the threshold would be charged only that: kinder than the
// board, so the guard is armed only once the control loop runs (boot's imports and model
// loading are long C calls), and stalls() counts every gap, which the soak reports and
// limits (a firmware path would recur every step, a hold does not).
#include <time.h>

#include "py/runtime.h"

unsigned int emutime_countdown = EMUTIME_EVERY;

static uint64_t guard_ns;  // 0: the guard is off
static uint64_t last_ns;  // the clock at the last look
static uint64_t stalled_ns;  // left out so far
static mp_uint_t stalls;
static double gap_sum, gap_sq;  // the ordinary gaps, exponentially weighted (ns, ns^2)
#define GAP_DECAY (1.0 / 4096)
#define GAP_BINS (10)
static mp_uint_t gap_bins[GAP_BINS];  // gaps between looks: < 4, 8, 16 ... 1024 us, more

static uint64_t cpu_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
    return (uint64_t)ts.tv_sec * 1000000000u + (uint64_t)ts.tv_nsec;
}

static uint64_t look(void) {
    uint64_t t = cpu_ns();
    if (guard_ns) {
        uint64_t gap = t - last_ns;
        int bin = 0;
        while (bin < GAP_BINS - 1 && gap >= (4000u << bin)) {
            bin++;
        }
        gap_bins[bin]++;
        if (gap > guard_ns) {
            // the firmware's likely share; the threshold until there is a mean: never free
            double part = gap_sum > 0 ? gap_sq / gap_sum : (double)guard_ns;
            stalled_ns += gap - (uint64_t)part;
            stalls++;
        } else {
            double g = (double)gap;
            gap_sum += g - gap_sum * GAP_DECAY;
            gap_sq += g * g - gap_sq * GAP_DECAY;
        }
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

// gaps(): how many gaps between two looks fell in each bin (< 4 us, < 8 ... , the rest)
static mp_obj_t emutime_gaps(void) {
    mp_obj_t items[GAP_BINS];
    for (int i = 0; i < GAP_BINS; i++) {
        items[i] = mp_obj_new_int_from_uint(gap_bins[i]);
    }
    return mp_obj_new_tuple(GAP_BINS, items);
}
static MP_DEFINE_CONST_FUN_OBJ_0(emutime_gaps_obj, emutime_gaps);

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
    { MP_ROM_QSTR(MP_QSTR_gaps), MP_ROM_PTR(&emutime_gaps_obj) },
};
static MP_DEFINE_CONST_DICT(emutime_globals, emutime_globals_table);

const mp_obj_module_t emutime_module = {
    .base = { &mp_type_module },
    .globals = (mp_obj_dict_t *)&emutime_globals,
};

MP_REGISTER_MODULE(MP_QSTR_emutime, emutime_module);
