/*
 * host_hal.h: the driver core's HAL on the host, for the HIL rig and the tests.
 *
 * Not firmware: the board's inputs (clock, encoder counts, e-stop, fault
 * causes, power readings) are fields that the caller (hil/c_firmware.py
 * through ctypes, or the sanitizer harness) sets before each call, and the
 * frames the core sends are queued here for the caller to put on its wire.
 * The HAL calls have no context argument, so the host_* entry points select
 * the host_hal they run against first: several drivers can live in one
 * process, one call at a time.
 */
#ifndef HOST_HAL_H
#define HOST_HAL_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "driver.h"

#define HOST_QUEUE_FRAMES 64u

struct host_frame {
    uint16_t id;
    uint8_t len;
    uint8_t data[8];
};

/* Inputs the caller sets, outputs the core leaves. Mirrored by ctypes in hil/c_firmware.py. */
struct host_hal {
    /* inputs */
    uint32_t now_us;
    int32_t cart_counts;
    int32_t pend_counts;
    uint8_t estop_input;
    uint16_t fault_causes; /* FaultFlags bits whose cause persists */
    uint16_t bus_voltage_10mv;
    int16_t motor_current_ma;
    /* outputs */
    uint32_t zero_requests; /* hal_zero_encoders() calls (the counts are zeroed here too) */
    uint8_t power_mode;     /* last hal_power_stage() */
    int16_t power_force_mn;
    uint32_t power_calls;
    uint32_t queued;   /* frames in `frames` */
    uint32_t overflow; /* frames refused: the queue was full */
    struct host_frame frames[HOST_QUEUE_FRAMES];
};

/* A flat copy of what the caller reads of the driver after a call. */
struct host_view {
    uint8_t state, handshake_ok, armed, motor_mode, watchdog_action, stale_commands, have_sync,
        command_for_last_sync;
    uint16_t faults, watchdog_timeout_us, force_limit_mn, last_command_cycle, last_sync_cycle;
    int16_t force_mn, cart_min_counts, cart_max_counts;
    uint32_t now_us, enabled_at_us, last_fresh_us, next_status_us, next_power_us, next_deadline_us;
    uint8_t watchdog_running; /* ENABLED: the watchdog or the arm timeout runs */
    uint32_t watchdog_deadline_us;
    uint32_t log_count;
    struct driver_stats stats;
};

size_t host_driver_size(void);
size_t host_hal_size(void);
size_t host_view_size(void);
void host_init(struct driver *d, struct host_hal *h, const struct driver_config *cfg);
void host_on_frame(struct driver *d, struct host_hal *h, uint16_t id, const uint8_t *data, uint8_t len);
void host_poll(struct driver *d, struct host_hal *h);
void host_latch(struct driver *d, struct host_hal *h, uint16_t flag);
void host_view(const struct driver *d, struct host_view *v);
/* The i-th transition ever logged (false if it has left the ring or not happened). */
bool host_transition(const struct driver *d, uint32_t i, struct driver_transition *out);
bool host_frame_valid(const struct driver *d, uint16_t id, const uint8_t *data, uint8_t len);

#endif /* HOST_HAL_H */
