// The emulator's interpreter only (not the device's): the VM calls emutime_hook() every
// EMUTIME_EVERY branches and returns, so that emutime can tell a host stall from the
// firmware's work (emutime.c). Forced into every file by micropython.mk; mpconfig.h
// defines these hooks only where a port has not.
#ifndef EMUTIME_HOOK_H
#define EMUTIME_HOOK_H

#define EMUTIME_EVERY (256)

extern unsigned int emutime_countdown;
void emutime_hook(void);

#define MICROPY_VM_HOOK_LOOP if (--emutime_countdown == 0) { emutime_hook(); }
#define MICROPY_VM_HOOK_RETURN MICROPY_VM_HOOK_LOOP
// the collector's loops look too (one count a heap word or block): gc.collect is the
// firmware's longest C call, and without looks inside it would be one long gap
#define MICROPY_GC_HOOK_LOOP(i) MICROPY_VM_HOOK_LOOP

#endif
