/*
 * driver_hal.h: what a board provides to the driver core (driver.c).
 *
 * Every call returns at once: no call may block, wait for hardware or take a
 * lock that an interrupt could hold. The core calls these from
 * driver_init(), driver_on_frame(), driver_poll() and driver_latch() only,
 * never from anywhere else, so a board that runs those four from one context
 * (its main loop, or one interrupt priority) needs no locking inside the HAL.
 *
 * Fault bits (`flag`) are the FaultFlags of rig.dbc (STATUS.faults), e.g.
 * RIG_STATUS_FAULTS_UNDERVOLTAGE_CHOICE.
 *
 * docs/firmware.md describes the contract; docs/firmware-board.md a
 * Cortex-M port. firmware_protocol/c/host/host_hal.c is the host's HAL that
 * the HIL rig runs the core with.
 */
#ifndef DRIVER_HAL_H
#define DRIVER_HAL_H

#include <stdbool.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Power-stage modes of hal_power_stage(). */
#define HAL_POWER_COAST 0u /* bridge off, high impedance: the cart rolls */
#define HAL_POWER_BRAKE 1u /* windings shorted: dynamic braking */
#define HAL_POWER_DRIVE 2u /* drive the motor at force_mn millinewtons */

/* Free-running microsecond clock; wraps at 2^32 (the core compares times only
 * by unsigned differences, so the wrap is harmless). */
uint32_t hal_now_us(void);

/* 32-bit accumulated quadrature count of the cart (linear) encoder. */
int32_t hal_cart_counts(void);

/* 32-bit accumulated quadrature count of the pendulum (angular) encoder. */
int32_t hal_pend_counts(void);

/* Both accumulators := 0 at the present pose (CONTROL ZERO_ENCODERS, power-up). */
void hal_zero_encoders(void);

/* The power stage: mode HAL_POWER_COAST, HAL_POWER_BRAKE, or HAL_POWER_DRIVE at
 * force_mn (already clamped by the core to the force limit and the motor's
 * 16.5 N; 0 for the other modes). */
void hal_power_stage(uint8_t mode, int16_t force_mn);

/* True while the hardware e-stop chain is open. */
bool hal_estop_input(void);

/* True while the cause of a level fault persists (UNDERVOLTAGE,
 * OVERTEMPERATURE, CAN_BUS error-passive or bus-off, CART_LIMIT: an end
 * switch pressed). Asked when RESET_FAULT decides which bits may clear and at
 * power-up for UNDERVOLTAGE, OVERTEMPERATURE and CAN_BUS. */
bool hal_fault_cause_active(uint16_t flag);

/* The DC bus voltage (10 mV steps) and the signed motor current (mA), for POWER. */
void hal_power_readings(uint16_t *bus_voltage_10mv, int16_t *motor_current_ma);

/* Queue one frame for the wire: `id` is the 11-bit CAN id (node_id << 5 |
 * cmd_id), `len` <= 8 data bytes. A serial board frames it with
 * serial_encode_frame(). Returns false if the queue is full (the frame is
 * lost; the core counts it in driver.stats.tx_dropped). */
bool hal_send_frame(uint16_t id, const uint8_t *data, uint8_t len);

#ifdef __cplusplus
}
#endif

#endif /* DRIVER_HAL_H */
