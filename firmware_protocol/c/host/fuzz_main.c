/*
 * fuzz_main.c: replays scripts through the driver core and the serial deframer,
 * for the sanitizer run (tests/test_c_driver_sanitizers.py builds it with
 * -fsanitize=address,undefined). Not firmware.
 *
 * A script (tests/data/c_driver_corpus/) is bytes: node_id, start_us (4, LE), then
 * records until the end: 'F' id(2) len(1) data[len] a frame (any length: the core
 * must refuse what is not 0..8); 'T' dt(4) time passes, one poll; 'K' cart(4)
 * pend(4) counts; 'E' b e-stop input; 'C' causes(2); 'L' flag(2) a board fault;
 * 'R' reboot; 'P' volts(2) amps(2); 'S' n(1) bytes[n] serial bytes through the
 * deframer, each good frame to the core. After every record the invariants of
 * docs/protocol.md are checked; a violation aborts.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "driver_hal.h"
#include "host_hal.h"

static struct driver drv;
static struct host_hal hal;
static struct driver_config cfg;
static struct serial_rx rx;

static void check(int ok, const char *what)
{
    if (!ok) {
        fprintf(stderr, "invariant broken: %s\n", what);
        abort();
    }
}

static void invariants(void)
{
    int32_t bound = drv.force_limit_mn < DRIVER_MOTOR_FORCE_LIMIT_MN ? drv.force_limit_mn : DRIVER_MOTOR_FORCE_LIMIT_MN;
    check(drv.state <= DRIVER_STATE_FAULT, "state in range");
    check((drv.faults != 0u) == (drv.state == DRIVER_STATE_FAULT), "faults exactly in FAULT");
    check(drv.motor_mode != HAL_POWER_DRIVE || drv.state == DRIVER_STATE_ENABLED, "driven only while ENABLED");
    check(drv.force_mn <= bound && drv.force_mn >= -bound, "force within the clamp");
    check(hal.power_mode == drv.motor_mode && hal.power_force_mn == drv.force_mn, "the HAL told what the core holds");
    check(hal.queued <= HOST_QUEUE_FRAMES, "bounded queue");
    hal.queued = 0; /* the wire took them */
}

static uint32_t le(const uint8_t *p, int n)
{
    uint32_t v = 0;
    for (int i = n - 1; i >= 0; i--) {
        v = (v << 8) | p[i];
    }
    return v;
}

static void run(const uint8_t *s, size_t n)
{
    size_t i = 5;
    if (n < 5) {
        return;
    }
    memset(&hal, 0, sizeof hal);
    memset(&cfg, 0, sizeof cfg);
    cfg.node_id = s[0] & 0x3Fu;
    cfg.cart_counts_per_m_centi = 5120000u;
    cfg.pend_counts_per_rev = 2048u;
    cfg.boot_force_limit_mn = 16500u;
    hal.now_us = le(s + 1, 4);
    host_init(&drv, &hal, &cfg);
    serial_rx_init(&rx);
    invariants();
    while (i < n) {
        uint8_t op = s[i++];
        size_t left = n - i;
        if (op == 'F' && left >= 3) {
            uint16_t id = (uint16_t)le(s + i, 2);
            uint8_t len = s[i + 2];
            uint8_t data[256];
            size_t have = left - 3 < len ? left - 3 : len;
            memset(data, 0xA5, sizeof data);
            memcpy(data, s + i + 3, have);
            host_on_frame(&drv, &hal, id, data, len);
            i += 3 + have;
        } else if (op == 'T' && left >= 4) {
            hal.now_us += le(s + i, 4);
            host_poll(&drv, &hal);
            i += 4;
        } else if (op == 'K' && left >= 8) {
            hal.cart_counts = (int32_t)le(s + i, 4);
            hal.pend_counts = (int32_t)le(s + i + 4, 4);
            i += 8;
        } else if (op == 'E' && left >= 1) {
            hal.estop_input = s[i++] & 1u;
        } else if (op == 'C' && left >= 2) {
            hal.fault_causes = (uint16_t)le(s + i, 2);
            i += 2;
        } else if (op == 'L' && left >= 2) {
            host_latch(&drv, &hal, (uint16_t)le(s + i, 2));
            i += 2;
        } else if (op == 'R') {
            host_init(&drv, &hal, &cfg);
        } else if (op == 'P' && left >= 4) {
            hal.bus_voltage_10mv = (uint16_t)le(s + i, 2);
            hal.motor_current_ma = (int16_t)le(s + i + 2, 2);
            i += 4;
        } else if (op == 'S' && left >= 1) {
            size_t count = s[i] < left - 1 ? s[i] : left - 1;
            i++;
            for (size_t k = 0; k < count; k++) {
                uint16_t id;
                uint8_t data[SERIAL_MAX_DATA], len, wire[SERIAL_MAX_WIRE];
                if (serial_rx_byte(&rx, s[i + k], &id, data, &len)) {
                    check(len <= SERIAL_MAX_DATA, "deframed length");
                    check(serial_encode_frame(id, data, len, wire, sizeof wire) == (size_t)len + 7u, "re-encodes");
                    host_on_frame(&drv, &hal, id, data, len);
                }
            }
            i += count;
        } else {
            break; /* an unknown op or a truncated record ends the script */
        }
        invariants();
    }
}

int main(int argc, char **argv)
{
    static uint8_t script[1 << 20];
    for (int a = 1; a < argc; a++) {
        FILE *f = fopen(argv[a], "rb");
        size_t n;
        if (f == NULL) {
            perror(argv[a]);
            return 2;
        }
        n = fread(script, 1, sizeof script, f);
        fclose(f);
        run(script, n);
    }
    printf("%d scripts\n", argc - 1);
    return 0;
}
