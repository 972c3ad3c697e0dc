EMUTIME_MOD_DIR := $(USERMOD_DIR)
SRC_USERMOD_C += $(EMUTIME_MOD_DIR)/emutime.c
# every file of the interpreter sees the VM hooks (emutime_hook.h): the stall guard
CFLAGS_USERMOD += -include $(EMUTIME_MOD_DIR)/emutime_hook.h
