/* board_config.h: every number of the rig that the Nucleo-F446RE firmware
 * depends on, in one place. Pins are listed here and, with the wiring, in
 * docs/firmware-board.md ("Pin map"); the build may override the defines
 * marked "build option" with -D (python -m firmware_protocol.boards build). */
#ifndef BOARD_CONFIG_H
#define BOARD_CONFIG_H

/* ---- identity (build options) ---- */
#ifndef BOARD_NODE_ID
#define BOARD_NODE_ID 0u                 /* 0..63: frame id = (node_id << 5) | cmd_id */
#endif
#define BOARD_FW_MAJOR 0u
#define BOARD_FW_MINOR 1u
#define BOARD_FW_PATCH 0u
/* Link: BOARD_LINK_SERIAL (USART2 on the ST-LINK virtual COM port) or BOARD_LINK_CAN. */
#if !defined(BOARD_LINK_SERIAL) && !defined(BOARD_LINK_CAN)
#define BOARD_LINK_SERIAL 1
#endif

/* ---- encoders: what ENCODER_REPORT says, and how the timers count ----
 * Both timers count every edge of both channels (x4). A 512-line (2048-count)
 * encoder on a 20-tooth GT2 pulley (40 mm a turn) is 51200 counts/m. */
#define BOARD_CART_COUNTS_PER_M_CENTI 5120000u   /* 51200.00 counts/m, in 0.01 steps */
#define BOARD_PEND_COUNTS_PER_REV     2048u
#define BOARD_CART_INVERT 0               /* 1: count the other way (CC1P) */
#define BOARD_PEND_INVERT 0
#define BOARD_ENCODER_FILTER 3u           /* ICxF: 8 samples at 90 MHz, a 89 ns glitch filter */

/* ---- power stage: the one motor constant ----
 * The force the motor gives at 100 % duty at the nominal bus voltage, stalled:
 * F = Kt * Vbus / (R * r_pulley). Measure it on the rig (docs/firmware-board.md,
 * "Motor constant"); duty = |force| / this, clamped to BOARD_PWM_MAX_PERMILLE. */
#define BOARD_FORCE_AT_FULL_DUTY_MN 16500u
#define BOARD_PWM_HZ            20000u    /* above hearing */
#define BOARD_PWM_MAX_PERMILLE  980u      /* bootstrap high-side drivers need off time */
#define BOARD_BOOT_FORCE_LIMIT_MN 16500u  /* the motor's 16.5 N (driver_rules.MOTOR_FORCE_LIMIT_N) */

/* ---- analogue inputs (12-bit ADC, 3.3 V reference) ---- */
#define BOARD_VREF_MV 3300u
/* Bus voltage through a 100k / 6.8k divider: 3.3 V at the pin is 51.8 V. */
#define BOARD_VBUS_DIVIDER_NUM 1068u      /* (100k + 6.8k) / 6.8k = 1068 / 68 */
#define BOARD_VBUS_DIVIDER_DEN 68u
#define BOARD_UNDERVOLTAGE_10MV 1800u     /* latch UNDERVOLTAGE below 18.00 V (24 V supply) */
#define BOARD_UNDERVOLTAGE_CLEAR_10MV 1900u /* cause gone above 19.00 V */
/* Motor current: a bidirectional Hall sensor, 1.65 V at 0 A, 110 mV/A. */
#define BOARD_CURRENT_ZERO_COUNTS 2048
#define BOARD_CURRENT_UA_PER_COUNT 7326   /* 3300 mV / 4095 / 0.110 V/A */

/* ---- clocks ---- */
#define BOARD_HSE_HZ   8000000u           /* ST-LINK MCO into OSC_IN (HSE bypass) */
#define BOARD_SYSCLK_HZ 180000000u
#define BOARD_APB1_HZ   45000000u         /* USART2, bxCAN; its timers run at 90 MHz */
#define BOARD_APB1_TIMER_HZ 90000000u
#define BOARD_APB2_TIMER_HZ 180000000u    /* TIM1 */

/* ---- links ---- */
#define BOARD_UART_BAUD 1000000u          /* rtctl/config.py link.baudrate default */
#define BOARD_CAN_BITRATE 1000000u

/* ---- the MCU's independent watchdog: a hung main loop resets the MCU ----
 * LSI 32 kHz / 4 = 8 kHz; 80 ticks = 10 ms nominal (6.8 .. 18.8 ms over the
 * LSI's 17 .. 47 kHz). Kicked only by the main loop. */
#define BOARD_IWDG_PRESCALER_CODE 0u      /* /4 */
#define BOARD_IWDG_RELOAD 79u

/* ---- pins (port, number); see the pin map table in docs/firmware-board.md ---- */
#define PIN_CART_A     GPIOA, 0u          /* TIM2_CH1, AF1, A0 */
#define PIN_CART_B     GPIOA, 1u          /* TIM2_CH2, AF1, A1 */
#define PIN_PEND_A     GPIOB, 6u          /* TIM4_CH1, AF2, D10 */
#define PIN_PEND_B     GPIOB, 7u          /* TIM4_CH2, AF2, CN7-21 */
#define PIN_PWM        GPIOA, 8u          /* TIM1_CH1, AF1, D7 */
#define PIN_DIR        GPIOA, 9u          /* D8 */
#define PIN_EN         GPIOA, 10u         /* D2, bridge enable, pulled down at the bridge */
#define PIN_BRAKE      GPIOB, 5u          /* D4 */
#define PIN_ESTOP      GPIOA, 6u          /* TIM1_BKIN, AF1, D12: high = chain open */
#define PIN_END_MIN    GPIOB, 4u          /* D5: high = switch open (hit or wire broken) */
#define PIN_END_MAX    GPIOB, 10u         /* D6 */
#define PIN_THERMOSTAT GPIOA, 7u          /* D11: high = hot (or wire broken) */
#define PIN_NFAULT     GPIOC, 7u          /* D9: bridge fault output, open drain, low = fault */
#define PIN_VBUS       GPIOA, 4u          /* A2, ADC1_IN4 */
#define PIN_IMOTOR     GPIOB, 0u          /* A3, ADC1_IN8 */
#define PIN_UART_TX    GPIOA, 2u          /* USART2_TX, AF7, ST-LINK VCP */
#define PIN_UART_RX    GPIOA, 3u          /* USART2_RX, AF7, ST-LINK VCP */
#define PIN_CAN_RX     GPIOB, 8u          /* CAN1_RX, AF9, D15 */
#define PIN_CAN_TX     GPIOB, 9u          /* CAN1_TX, AF9, D14 */
#define PIN_LED        GPIOA, 5u          /* LD2 */
#define ADC_CHANNEL_VBUS   4u
#define ADC_CHANNEL_IMOTOR 8u

#endif
