/*
 * driver.c: the motor driver's firmware core (see driver.h and docs/firmware.md).
 *
 * The rules are docs/protocol.md's; hil/firmware.py is the reference the
 * differential test (tests/test_c_driver_differential.py) holds this file to,
 * frame for frame. Times are uint32_t microseconds compared by signed
 * difference, so the clock's wrap at 2^32 changes nothing.
 */
#include "driver.h"

#include <string.h>

#include "driver_hal.h"
#include "rig.h"

#define CMD_BITS 5u
#define CMD_MASK 0x1Fu
#define MAX_STANDARD_ID 0x7FFu

#define F_WATCHDOG RIG_STATUS_FAULTS_WATCHDOG_CHOICE
#define F_ESTOP_COMMAND RIG_STATUS_FAULTS_ESTOP_COMMAND_CHOICE
#define F_ESTOP_INPUT RIG_STATUS_FAULTS_ESTOP_INPUT_CHOICE
#define F_OVERCURRENT RIG_STATUS_FAULTS_OVERCURRENT_CHOICE
#define F_CART_LIMIT RIG_STATUS_FAULTS_CART_LIMIT_CHOICE
#define F_ENCODER RIG_STATUS_FAULTS_ENCODER_CHOICE
#define F_UNDERVOLTAGE RIG_STATUS_FAULTS_UNDERVOLTAGE_CHOICE
#define F_OVERTEMPERATURE RIG_STATUS_FAULTS_OVERTEMPERATURE_CHOICE
#define F_CAN_BUS RIG_STATUS_FAULTS_CAN_BUS_CHOICE
#define F_VERSION_MISMATCH RIG_STATUS_FAULTS_VERSION_MISMATCH_CHOICE
#define F_ALL 0x3FFu

/* Power-stage faults always coast: braking needs a healthy power stage. */
#define ALWAYS_COAST (F_OVERCURRENT | F_UNDERVOLTAGE | F_OVERTEMPERATURE)
/* Events: their cause is gone once they are latched. */
#define EVENT_FAULTS (F_WATCHDOG | F_ESTOP_COMMAND | F_OVERCURRENT | F_ENCODER)
/* Level faults whose persisting cause latches again at power-up (besides the e-stop input). */
#define SEEN_AT_POWER_UP (F_UNDERVOLTAGE | F_OVERTEMPERATURE | F_CAN_BUS)

/* ---- small helpers --------------------------------------------------------------- */

/* True once `now` has reached `at` (wrap-safe for times < 2^31 us apart). */
static bool reached(uint32_t now, uint32_t at)
{
    return (int32_t)(now - at) >= 0;
}

static void send(struct driver *d, uint8_t cmd, const uint8_t *data, int size)
{
    uint16_t id = (uint16_t)(((uint16_t)d->cfg.node_id << CMD_BITS) | cmd);
    if (size < 0 || !hal_send_frame(id, data, (uint8_t)size)) {
        d->stats.tx_dropped++;
    }
}

static bool in_window(const struct driver *d, int32_t cart)
{
    return d->cart_min_counts <= cart && cart <= d->cart_max_counts;
}

static int16_t clamp_force(const struct driver *d, int16_t force_mn)
{
    int32_t bound = d->force_limit_mn < DRIVER_MOTOR_FORCE_LIMIT_MN ? d->force_limit_mn : DRIVER_MOTOR_FORCE_LIMIT_MN;
    int32_t f = force_mn;
    if (f > bound) {
        f = bound;
    }
    if (f < -bound) {
        f = -bound;
    }
    return (int16_t)f;
}

static void log_transition(struct driver *d, uint8_t why, uint8_t detail)
{
    struct driver_transition *t = &d->log[d->log_count % DRIVER_TRANSITION_LOG];
    t->t_us = d->now_us;
    t->faults = d->faults;
    t->state = d->state;
    t->why = why;
    t->detail = detail;
    d->log_count++;
}

static void set_power_stage(struct driver *d, uint8_t mode, int16_t force_mn)
{
    d->motor_mode = mode;
    d->force_mn = mode == HAL_POWER_DRIVE ? force_mn : 0;
    hal_power_stage(mode, d->force_mn);
}

/* The stop action: the motor stopped, the watchdog disarmed. */
static void stop(struct driver *d, bool coast)
{
    set_power_stage(d, coast ? HAL_POWER_COAST : HAL_POWER_BRAKE, 0);
    d->armed = false;
}

static bool action_coasts(const struct driver *d)
{
    return d->watchdog_action == DRIVER_ACTION_COAST;
}

/* ---- replies ----------------------------------------------------------------------- */

static void send_status(struct driver *d)
{
    struct rig_status_t m;
    uint8_t buf[RIG_STATUS_LENGTH];
    rig_status_init(&m);
    m.state = d->state;
    m.watchdog_armed = d->armed ? 1u : 0u;
    m.watchdog_action = d->watchdog_action;
    m.handshake_ok = d->handshake_ok ? 1u : 0u;
    m.faults = d->faults;
    m.last_command_cycle = d->last_command_cycle;
    m.applied_force = d->motor_mode == HAL_POWER_DRIVE ? d->force_mn : 0;
    m.stale_commands = d->stale_commands;
    send(d, RIG_STATUS_FRAME_ID, buf, rig_status_pack(buf, &m, sizeof buf));
}

static void send_version_and_encoders(struct driver *d)
{
    struct rig_version_report_t v;
    struct rig_encoder_report_t e;
    uint8_t buf[8];
    rig_version_report_init(&v);
    v.protocol_major = DRIVER_PROTOCOL_MAJOR;
    v.protocol_minor = DRIVER_PROTOCOL_MINOR;
    v.firmware_major = d->cfg.fw_major;
    v.firmware_minor = d->cfg.fw_minor;
    v.firmware_patch = d->cfg.fw_patch;
    send(d, RIG_VERSION_REPORT_FRAME_ID, buf, rig_version_report_pack(buf, &v, sizeof buf));
    /* ENCODER_REPORT follows every VERSION_REPORT (protocol 1.2) */
    rig_encoder_report_init(&e);
    e.cart_counts_per_m = d->cfg.cart_counts_per_m_centi;
    e.pend_counts_per_rev = d->cfg.pend_counts_per_rev & 0xFFFFFFu;
    send(d, RIG_ENCODER_REPORT_FRAME_ID, buf, rig_encoder_report_pack(buf, &e, sizeof buf));
}

static void send_watchdog_config(struct driver *d)
{
    struct rig_watchdog_config_t m;
    uint8_t buf[RIG_WATCHDOG_CONFIG_LENGTH];
    rig_watchdog_config_init(&m);
    m.timeout_us = d->watchdog_timeout_us;
    m.action = d->watchdog_action;
    send(d, RIG_WATCHDOG_CONFIG_FRAME_ID, buf, rig_watchdog_config_pack(buf, &m, sizeof buf));
}

static void send_limits_config(struct driver *d)
{
    struct rig_limits_config_t m;
    uint8_t buf[RIG_LIMITS_CONFIG_LENGTH];
    rig_limits_config_init(&m);
    m.force_limit = d->force_limit_mn;
    m.cart_min_counts = d->cart_min_counts;
    m.cart_max_counts = d->cart_max_counts;
    send(d, RIG_LIMITS_CONFIG_FRAME_ID, buf, rig_limits_config_pack(buf, &m, sizeof buf));
}

static void send_power(struct driver *d)
{
    struct rig_power_t m;
    uint8_t buf[RIG_POWER_LENGTH];
    uint16_t volts = 0;
    int16_t amps = 0;
    hal_power_readings(&volts, &amps);
    rig_power_init(&m);
    m.bus_voltage = volts;
    m.motor_current = amps;
    send(d, RIG_POWER_FRAME_ID, buf, rig_power_pack(buf, &m, sizeof buf));
}

/* ---- faults ------------------------------------------------------------------------ */

static void latch(struct driver *d, uint16_t flag, uint8_t why, uint8_t detail)
{
    uint8_t state_before = d->state;
    uint16_t faults_before = d->faults;
    flag &= F_ALL;
    if (flag == 0u) {
        return;
    }
    d->faults |= flag;
    if (flag & F_VERSION_MISMATCH) {
        d->handshake_ok = false;
    }
    /* any latched power-stage fault coasts, not only the one latching now (docs/protocol.md) */
    stop(d, (d->faults & ALWAYS_COAST) != 0u || action_coasts(d));
    d->state = DRIVER_STATE_FAULT;
    if (d->state != state_before || d->faults != faults_before) {
        log_transition(d, why, detail);
        send_status(d);
    }
}

static bool cause_gone(const struct driver *d, uint16_t bit)
{
    if (bit & EVENT_FAULTS) {
        return true;
    }
    if (bit == F_VERSION_MISMATCH) {
        return d->handshake_ok;
    }
    if (bit == F_CART_LIMIT) {
        return in_window(d, hal_cart_counts()) && !hal_fault_cause_active(bit);
    }
    if (bit == F_ESTOP_INPUT) {
        return !hal_estop_input();
    }
    return !hal_fault_cause_active(bit);
}

/* ---- time -------------------------------------------------------------------------- */

static bool deadline_of(const struct driver *d, uint32_t *at)
{
    if (d->state != DRIVER_STATE_ENABLED) {
        return false;
    }
    *at = d->armed ? d->last_fresh_us + d->watchdog_timeout_us : d->enabled_at_us + DRIVER_ARM_TIMEOUT_US;
    return true;
}

/* The next tick of a heartbeat: one period on, or a period from now if it fell behind. */
static uint32_t next_tick(uint32_t tick, uint32_t period, uint32_t now)
{
    tick += period;
    return reached(now, tick) ? now + period : tick;
}

/* What must be checked whenever the driver runs, in the HIL rig's order: the
 * e-stop input, the travel window, the heartbeats that are due, the watchdog. */
static void run_checks(struct driver *d, uint32_t now_us)
{
    uint32_t at;
    d->now_us = now_us;
    if (hal_estop_input() && !(d->faults & F_ESTOP_INPUT)) {
        latch(d, F_ESTOP_INPUT, DRIVER_WHY_ESTOP_INPUT, 0);
    }
    if (d->state == DRIVER_STATE_ENABLED && !in_window(d, hal_cart_counts())) {
        latch(d, F_CART_LIMIT, DRIVER_WHY_CART_LEFT_WINDOW, 0);
    }
    if (reached(now_us, d->next_status_us)) {
        send_status(d);
        d->next_status_us = next_tick(d->next_status_us, DRIVER_STATUS_PERIOD_US, now_us);
    }
    if (reached(now_us, d->next_power_us)) {
        send_power(d);
        d->next_power_us = next_tick(d->next_power_us, DRIVER_POWER_PERIOD_US, now_us);
    }
    if (deadline_of(d, &at) && reached(now_us, at)) {
        bool armed = d->armed;
        d->stats.watchdog_trips++;
        latch(d, F_WATCHDOG, armed ? DRIVER_WHY_WATCHDOG_EXPIRED : DRIVER_WHY_NEVER_ARMED, 0);
    }
}

/* ---- host messages ----------------------------------------------------------------- */

static void on_sync(struct driver *d, uint16_t cycle)
{
    struct rig_sensor_t m;
    uint8_t buf[RIG_SENSOR_LENGTH];
    bool missed = d->state == DRIVER_STATE_ENABLED && d->armed && d->have_sync && !d->command_for_last_sync;
    d->stats.syncs++;
    d->last_sync_cycle = cycle;
    d->have_sync = true;
    d->command_for_last_sync = false;
    /* the latch: both encoders and the clock, at once */
    d->latched_cart = hal_cart_counts();
    d->latched_pend = hal_pend_counts();
    d->latched_us = hal_now_us();
    rig_sensor_init(&m);
    m.cycle = cycle;
    m.cart_counts = (int16_t)(uint16_t)((uint32_t)d->latched_cart & 0xFFFFu); /* low 16 bits, two's complement */
    m.pend_counts = (int16_t)(uint16_t)((uint32_t)d->latched_pend & 0xFFFFu);
    m.driver_time_us = (uint16_t)(d->latched_us & 0xFFFu);
    m.state = d->state;
    m.command_missed = missed ? 1u : 0u;
    m.watchdog_armed = d->armed ? 1u : 0u;
    send(d, RIG_SENSOR_FRAME_ID, buf, rig_sensor_pack(buf, &m, sizeof buf));
}

static void on_command(struct driver *d, uint16_t cycle, int16_t force_mn, uint32_t now_us)
{
    if (d->state != DRIVER_STATE_ENABLED) {
        d->stats.ignored_commands++;
        return;
    }
    if (d->have_sync && cycle == d->last_sync_cycle && !d->command_for_last_sync) {
        d->command_for_last_sync = true;
        set_power_stage(d, HAL_POWER_DRIVE, clamp_force(d, force_mn));
        d->armed = true;
        d->last_fresh_us = now_us;
        d->last_command_cycle = cycle;
        d->stats.fresh_commands++;
    } else {
        if (d->stale_commands < DRIVER_STALE_COMMANDS_MAX) {
            d->stale_commands++;
        }
        d->stats.stale_commands++;
    }
}

static void on_control(struct driver *d, uint8_t request, uint32_t now_us)
{
    uint8_t state_before = d->state;
    uint16_t faults_before = d->faults;
    uint8_t why = DRIVER_WHY_ENABLE;
    switch (request) {
    case RIG_CONTROL_REQUEST_ENABLE_CHOICE:
        if (d->state == DRIVER_STATE_IDLE && d->handshake_ok) {
            d->state = DRIVER_STATE_ENABLED;
            d->armed = false;
            d->enabled_at_us = now_us;
            d->stale_commands = 0;
            d->have_sync = false;
            d->command_for_last_sync = false;
            if (!in_window(d, hal_cart_counts())) {
                /* never powered: the latch's STATUS is also this CONTROL's answer */
                latch(d, F_CART_LIMIT, DRIVER_WHY_ENABLED_OUTSIDE, 0);
                return;
            }
            set_power_stage(d, HAL_POWER_DRIVE, 0); /* bridge on at 0 N */
        }
        break;
    case RIG_CONTROL_REQUEST_DISABLE_CHOICE:
        why = DRIVER_WHY_DISABLE;
        if (d->state == DRIVER_STATE_ENABLED) {
            d->state = DRIVER_STATE_IDLE;
            stop(d, action_coasts(d));
        }
        break;
    case RIG_CONTROL_REQUEST_RESET_FAULT_CHOICE:
        why = DRIVER_WHY_RESET_FAULT;
        if (d->state == DRIVER_STATE_FAULT) {
            for (uint16_t bit = 1u; bit <= F_VERSION_MISMATCH; bit = (uint16_t)(bit << 1)) {
                if ((d->faults & bit) && cause_gone(d, bit)) {
                    d->faults = (uint16_t)(d->faults & ~bit);
                }
            }
            if (d->faults == 0u) {
                d->state = DRIVER_STATE_IDLE;
            }
        }
        break;
    case RIG_CONTROL_REQUEST_ZERO_ENCODERS_CHOICE:
        if (d->state == DRIVER_STATE_IDLE) {
            hal_zero_encoders();
        }
        break;
    default: /* REQUEST_STATUS */
        break;
    }
    if (d->state != state_before || d->faults != faults_before) {
        log_transition(d, why, 0);
    }
    send_status(d); /* every CONTROL is answered with STATUS, once */
}

static void on_hello(struct driver *d, uint8_t major)
{
    if (major == DRIVER_PROTOCOL_MAJOR) {
        d->handshake_ok = true;
    } else {
        latch(d, F_VERSION_MISMATCH, DRIVER_WHY_HELLO_MISMATCH, major);
    }
    send_version_and_encoders(d);
}

static void on_set_watchdog(struct driver *d, uint16_t timeout_us, uint8_t action)
{
    if (d->state == DRIVER_STATE_IDLE) {
        d->watchdog_timeout_us = timeout_us;
        d->watchdog_action = action;
    } else {
        d->stats.rejected_set_watchdog++;
    }
    send_watchdog_config(d);
}

static void on_set_limits(struct driver *d, uint16_t force_mn, int16_t cart_min, int16_t cart_max)
{
    if (d->state == DRIVER_STATE_IDLE && cart_min < cart_max) {
        d->force_limit_mn = force_mn;
        d->cart_min_counts = cart_min;
        d->cart_max_counts = cart_max;
    } else {
        d->stats.rejected_set_limits++;
    }
    send_limits_config(d);
}

/* ---- decoding: exactly what the Python codec accepts -------------------------------- */

/* One host message, decoded and range-checked. */
union host_message {
    struct rig_estop_t estop;
    struct rig_sync_t sync;
    struct rig_command_t command;
    struct rig_control_t control;
    struct rig_set_watchdog_t set_watchdog;
    struct rig_hello_t hello;
    struct rig_set_limits_t set_limits;
};

/* The command id of a valid host message for this node, with `out` filled; -1 otherwise. */
static int decode(const struct driver *d, uint16_t id, const uint8_t *data, uint8_t len, union host_message *out)
{
    uint8_t cmd;
    if (id > MAX_STANDARD_ID || (id >> CMD_BITS) != d->cfg.node_id || (data == NULL && len != 0u)) {
        return -1;
    }
    cmd = (uint8_t)(id & CMD_MASK);
    switch (cmd) {
    case RIG_ESTOP_FRAME_ID:
        if (len != RIG_ESTOP_LENGTH || rig_estop_unpack(&out->estop, data, len) != 0
            || !rig_estop_reason_is_in_range(out->estop.reason)) {
            return -1;
        }
        break;
    case RIG_SYNC_FRAME_ID:
        if (len != RIG_SYNC_LENGTH || rig_sync_unpack(&out->sync, data, len) != 0) {
            return -1;
        }
        break;
    case RIG_COMMAND_FRAME_ID:
        if (len != RIG_COMMAND_LENGTH || rig_command_unpack(&out->command, data, len) != 0
            || !rig_command_force_is_in_range(out->command.force)) {
            return -1;
        }
        break;
    case RIG_CONTROL_FRAME_ID:
        if (len != RIG_CONTROL_LENGTH || rig_control_unpack(&out->control, data, len) != 0
            || !rig_control_request_is_in_range(out->control.request)) {
            return -1;
        }
        break;
    case RIG_SET_WATCHDOG_FRAME_ID:
        if (len != RIG_SET_WATCHDOG_LENGTH || rig_set_watchdog_unpack(&out->set_watchdog, data, len) != 0
            || !rig_set_watchdog_timeout_us_is_in_range(out->set_watchdog.timeout_us)
            || !rig_set_watchdog_action_is_in_range(out->set_watchdog.action)) {
            return -1;
        }
        break;
    case RIG_HELLO_FRAME_ID:
        if (len != RIG_HELLO_LENGTH || rig_hello_unpack(&out->hello, data, len) != 0) {
            return -1;
        }
        break;
    case RIG_SET_LIMITS_FRAME_ID:
        if (len != RIG_SET_LIMITS_LENGTH || rig_set_limits_unpack(&out->set_limits, data, len) != 0
            || !rig_set_limits_force_limit_is_in_range(out->set_limits.force_limit)) {
            return -1;
        }
        break;
    default: /* a driver's message (our own echo) or an unknown id */
        return -1;
    }
    return cmd;
}

bool driver_frame_valid(const struct driver *d, uint16_t id, const uint8_t *data, uint8_t len)
{
    union host_message m;
    return decode(d, id, data, len, &m) >= 0;
}

/* ---- entry points ------------------------------------------------------------------ */

void driver_init(struct driver *d, const struct driver_config *cfg, uint32_t now_us)
{
    uint16_t still = 0u;
    memset(d, 0, sizeof *d);
    d->cfg = *cfg;
    d->cfg.node_id &= 0x3Fu;
    if (d->cfg.boot_force_limit_mn > DRIVER_MOTOR_FORCE_LIMIT_MN) {
        d->cfg.boot_force_limit_mn = DRIVER_MOTOR_FORCE_LIMIT_MN;
    }
    d->now_us = now_us;
    d->state = DRIVER_STATE_IDLE;
    d->watchdog_timeout_us = DRIVER_BOOT_WATCHDOG_TIMEOUT_US;
    d->watchdog_action = DRIVER_BOOT_WATCHDOG_ACTION;
    d->force_limit_mn = d->cfg.boot_force_limit_mn;
    d->cart_min_counts = DRIVER_BOOT_CART_MIN_COUNTS;
    d->cart_max_counts = DRIVER_BOOT_CART_MAX_COUNTS;
    d->next_status_us = now_us + DRIVER_STATUS_PERIOD_US;
    d->next_power_us = now_us + DRIVER_POWER_PERIOD_US;
    set_power_stage(d, HAL_POWER_COAST, 0); /* bridge off at power-up */
    hal_zero_encoders();
    if (hal_estop_input()) {
        still |= F_ESTOP_INPUT;
    }
    for (uint16_t bit = 1u; bit <= F_VERSION_MISMATCH; bit = (uint16_t)(bit << 1)) {
        if ((bit & SEEN_AT_POWER_UP) && hal_fault_cause_active(bit)) {
            still |= bit;
        }
    }
    if (still) {
        d->faults = still;
        d->state = DRIVER_STATE_FAULT;
    }
    log_transition(d, DRIVER_WHY_POWER_UP, 0);
    send_version_and_encoders(d);
    send_watchdog_config(d);
    send_limits_config(d);
    send_status(d);
}

void driver_on_frame(struct driver *d, uint16_t id, const uint8_t *data, uint8_t len, uint32_t now_us)
{
    union host_message m;
    int cmd;
    run_checks(d, now_us); /* a deadline that has passed acts before the frame */
    cmd = decode(d, id, data, len, &m);
    switch (cmd) {
    case RIG_ESTOP_FRAME_ID:
        d->stats.estops++;
        latch(d, F_ESTOP_COMMAND, DRIVER_WHY_ESTOP_COMMAND, m.estop.reason);
        break;
    case RIG_SYNC_FRAME_ID:
        on_sync(d, m.sync.cycle);
        break;
    case RIG_COMMAND_FRAME_ID:
        on_command(d, m.command.cycle, m.command.force, now_us);
        break;
    case RIG_CONTROL_FRAME_ID:
        on_control(d, m.control.request, now_us);
        break;
    case RIG_SET_WATCHDOG_FRAME_ID:
        on_set_watchdog(d, m.set_watchdog.timeout_us, m.set_watchdog.action);
        break;
    case RIG_HELLO_FRAME_ID:
        on_hello(d, m.hello.protocol_major);
        break;
    case RIG_SET_LIMITS_FRAME_ID:
        on_set_limits(d, m.set_limits.force_limit, m.set_limits.cart_min_counts, m.set_limits.cart_max_counts);
        break;
    default:
        d->stats.rx_ignored++;
        break;
    }
}

void driver_poll(struct driver *d, uint32_t now_us)
{
    run_checks(d, now_us);
}

void driver_latch(struct driver *d, uint16_t flag, uint32_t now_us)
{
    d->now_us = now_us;
    latch(d, flag, DRIVER_WHY_LATCHED, 0);
}

uint32_t driver_next_deadline(const struct driver *d)
{
    uint32_t best = d->next_status_us;
    uint32_t at;
    if ((int32_t)(d->next_power_us - d->now_us) < (int32_t)(best - d->now_us)) {
        best = d->next_power_us;
    }
    if (deadline_of(d, &at) && (int32_t)(at - d->now_us) < (int32_t)(best - d->now_us)) {
        best = at;
    }
    return best;
}

/* ---- serial framing ---------------------------------------------------------------- */

/* A table a byte (512 B of flash): on the Cortex-M4 the bitwise loop was most of a serial cycle. */
static const uint16_t crc16_table[256] = DRIVER_CRC16_TABLE_INIT;

uint16_t serial_crc16(const uint8_t *bytes, size_t n)
{
    uint16_t crc = 0xFFFFu;
    for (size_t i = 0; i < n; i++) {
        crc = (uint16_t)((crc << 8) ^ crc16_table[((crc >> 8) ^ bytes[i]) & 0xFFu]);
    }
    return crc;
}

size_t serial_encode_frame(uint16_t id, const uint8_t *data, uint8_t len, uint8_t *out, size_t cap)
{
    uint8_t raw[SERIAL_MAX_RAW];
    size_t n = 0, o, code_at;
    uint16_t crc;
    if (len > SERIAL_MAX_DATA || id > MAX_STANDARD_ID || out == NULL || (data == NULL && len != 0u)
        || cap < (size_t)len + 7u) { /* delimiter, COBS code, id 2, data, crc 2, delimiter */
        return 0;
    }
    raw[n++] = (uint8_t)(id & 0xFFu);
    raw[n++] = (uint8_t)(id >> 8);
    for (uint8_t i = 0; i < len; i++) {
        raw[n++] = data[i];
    }
    crc = serial_crc16(raw, n);
    raw[n++] = (uint8_t)(crc >> 8);
    raw[n++] = (uint8_t)(crc & 0xFFu);
    /* COBS (no block reaches 254 bytes here) */
    out[0] = 0x00u;
    code_at = 1;
    o = 2;
    for (size_t i = 0; i < n; i++) {
        if (raw[i] == 0u) {
            out[code_at] = (uint8_t)(o - code_at);
            code_at = o++;
        } else {
            out[o++] = raw[i];
        }
    }
    out[code_at] = (uint8_t)(o - code_at);
    out[o++] = 0x00u;
    return o;
}

void serial_rx_init(struct serial_rx *rx)
{
    memset(rx, 0, sizeof *rx);
}

/* COBS-decode rx->buf into raw (cobs.decode's rules); its length, or -1 if not COBS. */
static int cobs_decode(const struct serial_rx *rx, uint8_t *raw)
{
    size_t idx = 0, n = 0;
    while (idx < rx->len) {
        uint8_t code = rx->buf[idx++];
        size_t end = idx + code - 1u;
        if (code == 0u || end > rx->len) {
            return -1; /* a zero byte, or not enough bytes for the length code */
        }
        while (idx < end) {
            if (rx->buf[idx] == 0u) {
                return -1;
            }
            raw[n++] = rx->buf[idx++];
        }
        if (idx < rx->len && code < 0xFFu) {
            raw[n++] = 0u;
        }
    }
    return (int)n;
}

bool serial_rx_byte(struct serial_rx *rx, uint8_t byte, uint16_t *id, uint8_t *data, uint8_t *len)
{
    uint8_t raw[SERIAL_MAX_ENCODED];
    int n;
    uint16_t frame_id;
    if (byte != 0x00u) {
        if (rx->discarding) {
            return false;
        }
        if (rx->len >= SERIAL_MAX_ENCODED) {
            rx->discarding = true; /* longer than any frame: garbage or a lost delimiter */
            rx->len = 0;
            return false;
        }
        rx->buf[rx->len++] = byte;
        return false;
    }
    /* a delimiter ends whatever came before it */
    if (rx->discarding) {
        rx->discarding = false;
        rx->stats.oversize++;
        return false;
    }
    if (rx->len == 0u) {
        return false; /* back-to-back delimiters */
    }
    n = cobs_decode(rx, raw);
    rx->len = 0;
    if (n < 0) {
        rx->stats.framing_errors++;
        return false;
    }
    if (n < 4) {
        rx->stats.short_frames++;
        return false;
    }
    if (serial_crc16(raw, (size_t)n - 2u) != (uint16_t)(((uint16_t)raw[n - 2] << 8) | raw[n - 1])) {
        rx->stats.crc_errors++;
        return false;
    }
    frame_id = (uint16_t)(raw[0] | ((uint16_t)raw[1] << 8));
    if (frame_id > MAX_STANDARD_ID || n - 4 > (int)SERIAL_MAX_DATA) {
        rx->stats.bad_ids++;
        return false;
    }
    *id = frame_id;
    *len = (uint8_t)(n - 4);
    memcpy(data, raw + 2, (size_t)(n - 4));
    rx->stats.frames++;
    return true;
}
