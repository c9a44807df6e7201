/* board.h: what the Nucleo-F446RE board's modules offer each other and main.c.
 * driver_hal.h (the core's) is what they offer the driver core. */
#ifndef BOARD_H
#define BOARD_H

#include <stdbool.h>
#include <stdint.h>

#include "stm32f446.h"

struct driver;

/* clock.c: 180 MHz from the ST-LINK's 8 MHz (HSE bypass), HSI if it is absent. */
void clock_init(void);
bool clock_on_hse(void);

/* timebase.c: TIM5, a free-running 32-bit microsecond counter (hal_now_us). */
void timebase_init(void);

/* encoders.c: TIM2 (cart, 32 bits in hardware) and TIM4 (pendulum, 16 bits
 * extended to 32 in software; encoders_poll keeps the extension current). */
void encoders_init(void);
void encoders_poll(void);

/* power_stage.c: TIM1 PWM + DIR/EN/BRAKE. power_stage_safe() is the first
 * thing after reset and the last thing of every fault handler. */
void power_stage_safe(void);
void power_stage_init(void);

/* inputs.c: e-stop, end switches, thermostat, bridge fault, ADC. */
void inputs_init(void);
void inputs_poll(void);                               /* ADC results, filters */
void inputs_latch_faults(struct driver *d, uint32_t now_us); /* causes that just appeared */

/* link_serial.c or link_can.c: frames in and out. */
void link_init(void);
/* One received frame for this node, if any: true and the frame's fields. */
bool link_receive(uint16_t *id, uint8_t *data, uint8_t *len);
bool link_fault_active(void);                        /* CAN: error passive or bus-off */

/* iwdg.c */
void iwdg_start(void);
void iwdg_kick(void);
bool iwdg_caused_last_reset(void);

/* A pin's level and output, for the pin tuples of board_config.h. */
static inline bool pin_is_high(struct gpio_regs *port, unsigned pin)
{
    return ((port->IDR >> pin) & 1u) != 0u;
}

static inline void pin_write(struct gpio_regs *port, unsigned pin, bool high)
{
    port->BSRR = high ? (1u << pin) : (1u << (pin + 16u));
}

/* Configure a pin as a push-pull output, its level written before it drives. */
static inline void pin_output(struct gpio_regs *port, unsigned pin, bool high)
{
    pin_write(port, pin, high);
    gpio_configure(port, pin, GPIO_MODE_OUTPUT, GPIO_PULL_NONE, 0u);
}

#endif
