/* main.c: the Nucleo-F446RE motor driver. Power-up in the order that keeps
 * the bridge off (startup.c has already driven its pins to COAST), then one
 * loop that never blocks: the watchdog kick, the encoders' extension, the
 * ADC, the board's fault inputs, every received frame to the core, and
 * driver_poll. The core (firmware_protocol/c/driver.c) runs only here, in one
 * context, as driver_hal.h asks; the interrupts only move bytes and frames.
 * A pass takes a few microseconds (docs/firmware-board.md, "Cycle budget"),
 * well inside the core's 100 us for the watchdog's resolution. */
#include "board.h"
#include "board_config.h"
#include "driver.h"
#include "driver_hal.h"

#define FRAMES_PER_PASS 4u                 /* then poll again: one pass stays short */
#define LED_PERIOD_US_HSE 500000u          /* 1 Hz blink: running on the ST-LINK clock */
#define LED_PERIOD_US_HSI 125000u          /* 4 Hz: on the HSI, CAN timing not to be trusted */

static struct driver driver;

static const struct driver_config config = {
    .node_id = BOARD_NODE_ID,
    .fw_major = BOARD_FW_MAJOR,
    .fw_minor = BOARD_FW_MINOR,
    .fw_patch = BOARD_FW_PATCH,
    .cart_counts_per_m_centi = BOARD_CART_COUNTS_PER_M_CENTI,
    .pend_counts_per_rev = BOARD_PEND_COUNTS_PER_REV,
    .boot_force_limit_mn = BOARD_BOOT_FORCE_LIMIT_MN,
};

static void led_poll(uint32_t now_us)
{
    static uint32_t toggled_at;
    uint32_t period = clock_on_hse() ? LED_PERIOD_US_HSE : LED_PERIOD_US_HSI;
    if (now_us - toggled_at >= period) {
        toggled_at = now_us;
        GPIOA->ODR ^= 1u << 5;             /* LD2 (PIN_LED) */
    }
}

static void board_init(void)
{
    iwdg_start();                          /* first: a start-up that hangs resets */
    power_stage_safe();
    clock_init();
    timebase_init();
    power_stage_init();                    /* TIM1 PWM at 0 %, MOE off, the e-stop on its break input */
    encoders_init();
    inputs_init();
    link_init();
    pin_output(PIN_LED, false);
}

int main(void)
{
    uint16_t id;
    uint8_t data[8];
    uint8_t len;

    board_init();
    driver_init(&driver, &config, hal_now_us());   /* COAST, encoders 0, the boot announcements */
    for (;;) {
        iwdg_kick();
        encoders_poll();
        inputs_poll();
        inputs_latch_faults(&driver, hal_now_us());
        for (unsigned n = 0; n < FRAMES_PER_PASS && link_receive(&id, data, &len); n++) {
            driver_on_frame(&driver, id, data, len, hal_now_us());
        }
        driver_poll(&driver, hal_now_us());
        led_poll(hal_now_us());
    }
}
