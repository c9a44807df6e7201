/*
 * Line-oriented harness around the generated rig.c, used by
 * tests/test_protocol_c.py to check that the firmware's pack/unpack agrees
 * byte-for-byte with the Python codec. Not part of the firmware.
 *
 * stdin, one request per line; stdout, one answer per line:
 *   S cycle cart pend time state missed armed  -> packed SENSOR as hex
 *   s HEX                                      -> unpacked SENSOR fields
 *   C cycle force_mN                           -> packed COMMAND as hex
 *   c HEX                                      -> unpacked COMMAND fields
 *   W                                          -> boot watchdog config: timeout_us action
 *   V                                          -> VERSION_REPORT init: protocol major minor
 *   L                                          -> boot limits: force_mN cart_min cart_max
 *   l HEX                                      -> unpacked SET_LIMITS: force_mN cart_min cart_max
 *   p HEX                                      -> unpacked POWER: bus_10mV current_mA
 *   E cart_centicounts pend                    -> packed ENCODER_REPORT as hex
 *   e HEX                                      -> unpacked ENCODER_REPORT: cart_centicounts pend
 * Any failure prints "ERR".
 */
#include <stdio.h>
#include <string.h>

#include "rig.h"

static void print_hex(const uint8_t *data, int size)
{
    for (int i = 0; i < size; i++) {
        printf("%02x", data[i]);
    }
    printf("\n");
}

static int parse_hex(const char *text, uint8_t *out, size_t capacity)
{
    size_t length = strlen(text);
    if (length % 2 != 0 || length / 2 > capacity) {
        return -1;
    }
    for (size_t i = 0; i < length / 2; i++) {
        unsigned int byte;
        if (sscanf(text + 2 * i, "%2x", &byte) != 1) {
            return -1;
        }
        out[i] = (uint8_t)byte;
    }
    return (int)(length / 2);
}

static void pack_sensor(const char *args)
{
    unsigned int cycle, time_us, state, missed, armed;
    int cart, pend;
    struct rig_sensor_t msg;
    uint8_t data[RIG_SENSOR_LENGTH];

    if (sscanf(args, "%u %d %d %u %u %u %u", &cycle, &cart, &pend, &time_us, &state, &missed, &armed) != 7) {
        printf("ERR\n");
        return;
    }
    rig_sensor_init(&msg);
    msg.cycle = (uint16_t)cycle;
    msg.cart_counts = (int16_t)cart;
    msg.pend_counts = (int16_t)pend;
    msg.driver_time_us = (uint16_t)time_us;
    msg.state = (uint8_t)state;
    msg.command_missed = (uint8_t)missed;
    msg.watchdog_armed = (uint8_t)armed;
    int size = rig_sensor_pack(data, &msg, sizeof(data));
    if (size != RIG_SENSOR_LENGTH) {
        printf("ERR\n");
        return;
    }
    print_hex(data, size);
}

static void unpack_sensor(const char *hex)
{
    uint8_t data[8];
    struct rig_sensor_t msg;
    int size = parse_hex(hex, data, sizeof(data));
    if (size < 0 || rig_sensor_unpack(&msg, data, (size_t)size) != 0) {
        printf("ERR\n");
        return;
    }
    printf("%u %d %d %u %u %u %u\n", msg.cycle, msg.cart_counts, msg.pend_counts, msg.driver_time_us,
           msg.state, msg.command_missed, msg.watchdog_armed);
}

static void pack_command(const char *args)
{
    unsigned int cycle;
    int force_mn;
    struct rig_command_t msg;
    uint8_t data[RIG_COMMAND_LENGTH];

    if (sscanf(args, "%u %d", &cycle, &force_mn) != 2) {
        printf("ERR\n");
        return;
    }
    rig_command_init(&msg);
    msg.cycle = (uint16_t)cycle;
    msg.force = (int16_t)force_mn;
    int size = rig_command_pack(data, &msg, sizeof(data));
    if (size != RIG_COMMAND_LENGTH) {
        printf("ERR\n");
        return;
    }
    print_hex(data, size);
}

static void unpack_command(const char *hex)
{
    uint8_t data[8];
    struct rig_command_t msg;
    int size = parse_hex(hex, data, sizeof(data));
    if (size < 0 || rig_command_unpack(&msg, data, (size_t)size) != 0) {
        printf("ERR\n");
        return;
    }
    printf("%u %d\n", msg.cycle, msg.force);
}

static void unpack_set_limits(const char *hex)
{
    uint8_t data[8];
    struct rig_set_limits_t msg;
    int size = parse_hex(hex, data, sizeof(data));
    if (size < 0 || rig_set_limits_unpack(&msg, data, (size_t)size) != 0) {
        printf("ERR\n");
        return;
    }
    printf("%u %d %d\n", msg.force_limit, msg.cart_min_counts, msg.cart_max_counts);
}

static void unpack_power(const char *hex)
{
    uint8_t data[8];
    struct rig_power_t msg;
    int size = parse_hex(hex, data, sizeof(data));
    if (size < 0 || rig_power_unpack(&msg, data, (size_t)size) != 0) {
        printf("ERR\n");
        return;
    }
    printf("%u %d\n", msg.bus_voltage, msg.motor_current);
}

static void pack_encoder_report(const char *args)
{
    unsigned long cart, pend;
    struct rig_encoder_report_t msg;
    uint8_t data[RIG_ENCODER_REPORT_LENGTH];

    if (sscanf(args, "%lu %lu", &cart, &pend) != 2) {
        printf("ERR\n");
        return;
    }
    rig_encoder_report_init(&msg);
    msg.cart_counts_per_m = (uint32_t)cart;
    msg.pend_counts_per_rev = (uint32_t)pend;
    int size = rig_encoder_report_pack(data, &msg, sizeof(data));
    if (size != RIG_ENCODER_REPORT_LENGTH) {
        printf("ERR\n");
        return;
    }
    print_hex(data, size);
}

static void unpack_encoder_report(const char *hex)
{
    uint8_t data[8];
    struct rig_encoder_report_t msg;
    int size = parse_hex(hex, data, sizeof(data));
    if (size < 0 || rig_encoder_report_unpack(&msg, data, (size_t)size) != 0) {
        printf("ERR\n");
        return;
    }
    printf("%lu %lu\n", (unsigned long)msg.cart_counts_per_m, (unsigned long)msg.pend_counts_per_rev);
}

int main(void)
{
    char line[256];

    while (fgets(line, sizeof(line), stdin) != NULL) {
        line[strcspn(line, "\r\n")] = '\0';
        const char *args = line[0] != '\0' && line[1] == ' ' ? line + 2 : "";
        switch (line[0]) {
        case 'S': pack_sensor(args); break;
        case 's': unpack_sensor(args); break;
        case 'C': pack_command(args); break;
        case 'c': unpack_command(args); break;
        case 'W': {
            struct rig_watchdog_config_t config;
            rig_watchdog_config_init(&config);
            printf("%u %u\n", config.timeout_us, config.action);
            break;
        }
        case 'V': {
            struct rig_version_report_t report;
            rig_version_report_init(&report);
            printf("%u %u\n", report.protocol_major, report.protocol_minor);
            break;
        }
        case 'L': {
            struct rig_limits_config_t limits;
            rig_limits_config_init(&limits);
            printf("%u %d %d\n", limits.force_limit, limits.cart_min_counts, limits.cart_max_counts);
            break;
        }
        case 'l': unpack_set_limits(args); break;
        case 'p': unpack_power(args); break;
        case 'E': pack_encoder_report(args); break;
        case 'e': unpack_encoder_report(args); break;
        default: printf("ERR\n"); break;
        }
        fflush(stdout);
    }
    return 0;
}
