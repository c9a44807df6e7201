/*
 * driver.h: the motor driver's firmware core, portable C99.
 *
 * The state machine of docs/protocol.md (IDLE / ENABLED / FAULT, latched
 * faults, watchdog and arm timeout, stale COMMANDs, SET_LIMITS and
 * SET_WATCHDOG in IDLE only, the handshake, SENSOR at every SYNC, STATUS and
 * POWER heartbeats, the boot announcements), on the generated pack/unpack of
 * rig.h and the board's HAL (driver_hal.h). No heap, no blocking, fixed-size
 * buffers; every input is bounded: a frame of another node, an unknown id, a
 * wrong length or a signal outside its DBC range is ignored (and counted in
 * stats.rx_ignored), as the Python codec rejects it.
 *
 * A board calls:
 *   driver_init()      once at power-up (a reboot is a power-up);
 *   driver_on_frame()  for every received frame (CAN: the arbitration id and
 *                      data; serial: what serial_rx_byte() returned);
 *   driver_poll()      from its main loop, as often as it can (at least every
 *                      100 us for the watchdog's resolution; driver_next_deadline()
 *                      says when it is next needed);
 *   driver_latch()     when one of its own fault inputs fires (overcurrent,
 *                      encoder error, over-temperature, ...).
 * All four from one context (see driver_hal.h). docs/firmware.md has the rest.
 */
#ifndef DRIVER_H
#define DRIVER_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "driver_rules.h"

#ifdef __cplusplus
extern "C" {
#endif

/* What the board is: its node id on the bus, its firmware version, what its
 * encoders count (sent in ENCODER_REPORT) and its boot force limit (mN, the
 * LIMITS_CONFIG after power-up; DRIVER_MOTOR_FORCE_LIMIT_MN at most). */
struct driver_config {
    uint8_t node_id; /* 0..63 */
    uint8_t fw_major, fw_minor, fw_patch;
    uint32_t cart_counts_per_m_centi; /* hundredths of a count per metre */
    uint32_t pend_counts_per_rev;     /* 0 .. 2^24 - 1 */
    uint16_t boot_force_limit_mn;
};

/* Driver states (SENSOR.state, STATUS.state). */
#define DRIVER_STATE_IDLE 0u
#define DRIVER_STATE_ENABLED 1u
#define DRIVER_STATE_FAULT 2u

/* Why the state or the fault bits changed (struct driver_transition.why). */
enum driver_why {
    DRIVER_WHY_POWER_UP = 0,           /* driver_init(): boot or reboot */
    DRIVER_WHY_ENABLE = 1,             /* CONTROL ENABLE accepted */
    DRIVER_WHY_DISABLE = 2,            /* CONTROL DISABLE */
    DRIVER_WHY_RESET_FAULT = 3,        /* CONTROL RESET_FAULT cleared bits */
    DRIVER_WHY_WATCHDOG_EXPIRED = 4,   /* armed, no fresh COMMAND for timeout_us */
    DRIVER_WHY_NEVER_ARMED = 5,        /* ENABLED ARM_TIMEOUT_US without a fresh COMMAND */
    DRIVER_WHY_CART_LEFT_WINDOW = 6,   /* the travel window, while ENABLED */
    DRIVER_WHY_ENABLED_OUTSIDE = 7,    /* ENABLE with the cart outside the window */
    DRIVER_WHY_ESTOP_COMMAND = 8,      /* ESTOP frame; detail = its reason */
    DRIVER_WHY_ESTOP_INPUT = 9,        /* the hardware e-stop chain opened */
    DRIVER_WHY_HELLO_MISMATCH = 10,    /* HELLO with another major; detail = that major */
    DRIVER_WHY_LATCHED = 11            /* driver_latch(): a board's fault input */
};

/* One state or fault-bit change, kept in a small ring for a log or a test. */
struct driver_transition {
    uint32_t t_us;
    uint16_t faults; /* after the change */
    uint8_t state;   /* after the change */
    uint8_t why;     /* enum driver_why */
    uint8_t detail;
};

#define DRIVER_TRANSITION_LOG 16u /* a power of two */

/* Counters since driver_init() (a reboot zeroes them, as it does the wire's). */
struct driver_stats {
    uint32_t syncs;
    uint32_t fresh_commands;
    uint32_t stale_commands;   /* not saturated, unlike STATUS.stale_commands */
    uint32_t ignored_commands; /* COMMANDs in IDLE or FAULT */
    uint32_t watchdog_trips;   /* expiries and arm timeouts */
    uint32_t estops;
    uint32_t rejected_set_watchdog;
    uint32_t rejected_set_limits;
    uint32_t rx_ignored; /* frames not for us, unknown, wrong length, out of range */
    uint32_t tx_dropped; /* hal_send_frame() said the queue was full */
};

/* The whole driver; the board allocates it (static storage), never the heap.
 * Read it freely; write it only through the functions below. */
struct driver {
    struct driver_config cfg;
    /* state machine */
    uint8_t state;
    uint16_t faults;
    bool handshake_ok;
    bool armed;
    /* power stage as last commanded through hal_power_stage() */
    uint8_t motor_mode; /* HAL_POWER_* */
    int16_t force_mn;   /* the clamped set-point; 0 unless DRIVE */
    /* configuration (boot values from the DBC start values, driver_rules.h) */
    uint16_t watchdog_timeout_us;
    uint8_t watchdog_action; /* DRIVER_ACTION_COAST / _BRAKE */
    uint16_t force_limit_mn;
    int16_t cart_min_counts, cart_max_counts;
    /* cycles and commands */
    bool have_sync;         /* a SYNC has come since ENABLE (or boot) */
    uint16_t last_sync_cycle;
    bool command_for_last_sync;
    uint16_t last_command_cycle;
    uint8_t stale_commands; /* STATUS.stale_commands: since ENABLE, saturating */
    /* time */
    uint32_t now_us; /* the time of the last call: the reference for comparing wrapped times */
    uint32_t enabled_at_us;
    uint32_t last_fresh_us;
    uint32_t next_status_us;
    uint32_t next_power_us;
    /* the latch of the last SYNC */
    int32_t latched_cart, latched_pend;
    uint32_t latched_us;
    /* records */
    struct driver_transition log[DRIVER_TRANSITION_LOG];
    uint32_t log_count; /* transitions ever logged; entry i is log[i % DRIVER_TRANSITION_LOG] */
    struct driver_stats stats;
};

/* Power-up: IDLE, no handshake, the boot watchdog config and limits, the
 * bridge off, encoders zeroed, a level fault whose cause persists latched at
 * once (e-stop input, under-voltage, over-temperature, CAN bus), then the
 * boot announcements: VERSION_REPORT, ENCODER_REPORT, WATCHDOG_CONFIG,
 * LIMITS_CONFIG, STATUS. The heartbeats count from now_us. */
void driver_init(struct driver *d, const struct driver_config *cfg, uint32_t now_us);

/* One received frame at now_us. Time checks first (as driver_poll), then the
 * frame; anything not a valid host message for this node is ignored. SYNC
 * latches both encoders and the clock through the HAL and answers SENSOR. */
void driver_on_frame(struct driver *d, uint16_t id, const uint8_t *data, uint8_t len, uint32_t now_us);

/* The e-stop input, the travel window (while ENABLED), the watchdog and the
 * arm timeout, then the STATUS and POWER heartbeats that are due. */
void driver_poll(struct driver *d, uint32_t now_us);

/* A board's fault input fired: latch the FaultFlags bit `flag`, stop the
 * motor (coast for the power-stage faults), FAULT, STATUS. */
void driver_latch(struct driver *d, uint16_t flag, uint32_t now_us);

/* The earliest time driver_poll() has work (watchdog or arm deadline, a
 * heartbeat); always some time, since the heartbeats always run. */
uint32_t driver_next_deadline(const struct driver *d);

/* True if (id, data, len) is a host message for this node that the Python
 * codec would accept: known id, exact length, every signal in its DBC range. */
bool driver_frame_valid(const struct driver *d, uint16_t id, const uint8_t *data, uint8_t len);

/* ---- serial framing: 0x00 | COBS(id_lo id_hi data crc_hi crc_lo) | 0x00 ----
 * CRC-16/IBM-3740 over id + data, as firmware_protocol/serial_framing.py. */

#define SERIAL_MAX_DATA 8u
#define SERIAL_MAX_RAW (2u + SERIAL_MAX_DATA + 2u)  /* 12 */
#define SERIAL_MAX_ENCODED (SERIAL_MAX_RAW + 1u)    /* 13: COBS adds one byte */
#define SERIAL_MAX_WIRE (SERIAL_MAX_ENCODED + 2u)   /* 15, both delimiters */

/* CRC-16/IBM-3740 (poly 0x1021, init 0xFFFF, no reflection, xorout 0). */
uint16_t serial_crc16(const uint8_t *bytes, size_t n);

/* The whole wire frame of one CAN frame into out (both delimiters); returns
 * its length, or 0 if len > 8, id > 0x7FF or cap is too small. */
size_t serial_encode_frame(uint16_t id, const uint8_t *data, uint8_t len, uint8_t *out, size_t cap);

/* Counters of the deframer: every rejected frame is in exactly one. */
struct serial_rx_stats {
    uint32_t frames;         /* good frames returned */
    uint32_t framing_errors; /* not COBS */
    uint32_t short_frames;   /* shorter than id + CRC */
    uint32_t crc_errors;
    uint32_t bad_ids;        /* id beyond 11 bits */
    uint32_t oversize;       /* more than SERIAL_MAX_ENCODED bytes without a delimiter */
};

/* A byte-at-a-time deframer with a fixed buffer. */
struct serial_rx {
    uint8_t buf[SERIAL_MAX_ENCODED];
    uint8_t len;
    bool discarding; /* inside an oversize run: drop until the next delimiter */
    struct serial_rx_stats stats;
};

void serial_rx_init(struct serial_rx *rx);

/* Feed one byte. True when it completed a good frame (COBS valid, CRC good,
 * an 11-bit id): then *id, data[0..*len) (data has room for 8) hold it. */
bool serial_rx_byte(struct serial_rx *rx, uint8_t byte, uint16_t *id, uint8_t *data, uint8_t *len);

#ifdef __cplusplus
}
#endif

#endif /* DRIVER_H */
