/*
 * host_hal.c: the driver core's HAL on the host (see host_hal.h).
 */
#include "host_hal.h"

#include <string.h>

#include "driver_hal.h"

static struct host_hal *current; /* the host_hal of the call in progress */

static void select_hal(struct host_hal *h)
{
    current = h;
}

uint32_t hal_now_us(void)
{
    return current->now_us;
}

int32_t hal_cart_counts(void)
{
    return current->cart_counts;
}

int32_t hal_pend_counts(void)
{
    return current->pend_counts;
}

void hal_zero_encoders(void)
{
    current->cart_counts = 0;
    current->pend_counts = 0;
    current->zero_requests++;
}

void hal_power_stage(uint8_t mode, int16_t force_mn)
{
    current->power_mode = mode;
    current->power_force_mn = force_mn;
    current->power_calls++;
}

bool hal_estop_input(void)
{
    return current->estop_input != 0u;
}

bool hal_fault_cause_active(uint16_t flag)
{
    return (current->fault_causes & flag) != 0u;
}

void hal_power_readings(uint16_t *bus_voltage_10mv, int16_t *motor_current_ma)
{
    *bus_voltage_10mv = current->bus_voltage_10mv;
    *motor_current_ma = current->motor_current_ma;
}

bool hal_send_frame(uint16_t id, const uint8_t *data, uint8_t len)
{
    struct host_frame *f;
    if (current->queued >= HOST_QUEUE_FRAMES || len > 8u) {
        current->overflow++;
        return false;
    }
    f = &current->frames[current->queued++];
    f->id = id;
    f->len = len;
    memset(f->data, 0, sizeof f->data);
    memcpy(f->data, data, len);
    return true;
}

size_t host_driver_size(void)
{
    return sizeof(struct driver);
}

size_t host_hal_size(void)
{
    return sizeof(struct host_hal);
}

size_t host_view_size(void)
{
    return sizeof(struct host_view);
}

void host_init(struct driver *d, struct host_hal *h, const struct driver_config *cfg)
{
    select_hal(h);
    driver_init(d, cfg, h->now_us);
}

void host_on_frame(struct driver *d, struct host_hal *h, uint16_t id, const uint8_t *data, uint8_t len)
{
    select_hal(h);
    driver_on_frame(d, id, data, len, h->now_us);
}

void host_poll(struct driver *d, struct host_hal *h)
{
    select_hal(h);
    driver_poll(d, h->now_us);
}

void host_latch(struct driver *d, struct host_hal *h, uint16_t flag)
{
    select_hal(h);
    driver_latch(d, flag, h->now_us);
}

void host_view(const struct driver *d, struct host_view *v)
{
    memset(v, 0, sizeof *v);
    v->state = d->state;
    v->handshake_ok = d->handshake_ok;
    v->armed = d->armed;
    v->motor_mode = d->motor_mode;
    v->watchdog_action = d->watchdog_action;
    v->stale_commands = d->stale_commands;
    v->have_sync = d->have_sync;
    v->command_for_last_sync = d->command_for_last_sync;
    v->faults = d->faults;
    v->watchdog_timeout_us = d->watchdog_timeout_us;
    v->force_limit_mn = d->force_limit_mn;
    v->last_command_cycle = d->last_command_cycle;
    v->last_sync_cycle = d->last_sync_cycle;
    v->force_mn = d->force_mn;
    v->cart_min_counts = d->cart_min_counts;
    v->cart_max_counts = d->cart_max_counts;
    v->now_us = d->now_us;
    v->enabled_at_us = d->enabled_at_us;
    v->last_fresh_us = d->last_fresh_us;
    v->next_status_us = d->next_status_us;
    v->next_power_us = d->next_power_us;
    v->next_deadline_us = driver_next_deadline(d);
    v->watchdog_running = d->state == DRIVER_STATE_ENABLED;
    v->watchdog_deadline_us = d->armed ? d->last_fresh_us + d->watchdog_timeout_us
                                       : d->enabled_at_us + DRIVER_ARM_TIMEOUT_US;
    v->log_count = d->log_count;
    v->stats = d->stats;
}

bool host_transition(const struct driver *d, uint32_t i, struct driver_transition *out)
{
    if (i >= d->log_count || d->log_count - i > DRIVER_TRANSITION_LOG) {
        return false;
    }
    *out = d->log[i % DRIVER_TRANSITION_LOG];
    return true;
}

bool host_frame_valid(const struct driver *d, uint16_t id, const uint8_t *data, uint8_t len)
{
    return driver_frame_valid(d, id, data, len);
}
