// The emulator's own C module (not on the device): this thread's CPU time, to the
// microsecond, for the cost model (firmware/boards/emu.py, hil/cost.py).
//
// Linux's /proc/thread-self/schedstat only moves at scheduler ticks (4 ms here), far too
// coarse to charge a control step of tens of microseconds; CLOCK_THREAD_CPUTIME_ID reads
// the running thread's exact runtime. The value wraps at 2**29 us so that it stays a
// small int on a 32-bit port (no allocation per call); callers take differences.
#include <time.h>

#include "py/runtime.h"

static mp_obj_t emutime_thread_cpu_us(void) {
    struct timespec ts;
    clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
    uint64_t us = (uint64_t)ts.tv_sec * 1000000u + (uint64_t)ts.tv_nsec / 1000u;
    return MP_OBJ_NEW_SMALL_INT((mp_int_t)(us & 0x1FFFFFFFu));
}
static MP_DEFINE_CONST_FUN_OBJ_0(emutime_thread_cpu_us_obj, emutime_thread_cpu_us);

static const mp_rom_map_elem_t emutime_globals_table[] = {
    { MP_ROM_QSTR(MP_QSTR___name__), MP_ROM_QSTR(MP_QSTR_emutime) },
    { MP_ROM_QSTR(MP_QSTR_thread_cpu_us), MP_ROM_PTR(&emutime_thread_cpu_us_obj) },
};
static MP_DEFINE_CONST_DICT(emutime_globals, emutime_globals_table);

const mp_obj_module_t emutime_module = {
    .base = { &mp_type_module },
    .globals = (mp_obj_dict_t *)&emutime_globals,
};

MP_REGISTER_MODULE(MP_QSTR_emutime, emutime_module);
