/* encoders.c: both quadrature encoders in timer encoder mode 3 (every edge of
 * A and B, x4), with a glitch filter on both inputs.
 *   cart     TIM2, 32-bit counter: the hardware count is the accumulator.
 *   pendulum TIM4, 16-bit counter, extended to 32 bits here: each read adds
 *            the signed 16-bit difference since the last one, exact while the
 *            pendulum moves less than 32768 counts (16 turns) between two
 *            reads; the main loop reads it every pass (microseconds apart).
 * Only the main loop calls these (no interrupt touches the state). */
#include "board.h"
#include "board_config.h"
#include "driver_hal.h"

static int32_t pend_accumulated;
static uint16_t pend_last_raw;

static void encoder_timer_init(struct tim_regs *tim, uint32_t arr, bool invert)
{
    tim->CR1 = 0u;
    tim->SMCR = TIM_SMCR_SMS_ENC3;
    tim->CCMR1 = TIM_CCMR1_CC1S_TI1 | TIM_CCMR1_CC2S_TI2
               | TIM_CCMR1_IC1F(BOARD_ENCODER_FILTER) | TIM_CCMR1_IC2F(BOARD_ENCODER_FILTER);
    tim->CCER = invert ? TIM_CCER_CC1P : 0u;  /* inverting TI1 reverses the count */
    tim->PSC = 0u;
    tim->ARR = arr;
    tim->EGR = TIM_EGR_UG;
    tim->CNT = 0u;
    tim->CR1 = TIM_CR1_CEN;
}

void encoders_init(void)
{
    RCC->APB1ENR |= RCC_APB1ENR_TIM2 | RCC_APB1ENR_TIM4;
    (void)RCC->APB1ENR;
    gpio_configure(PIN_CART_A, GPIO_MODE_AF, GPIO_PULL_UP, 1u);
    gpio_configure(PIN_CART_B, GPIO_MODE_AF, GPIO_PULL_UP, 1u);
    gpio_configure(PIN_PEND_A, GPIO_MODE_AF, GPIO_PULL_UP, 2u);
    gpio_configure(PIN_PEND_B, GPIO_MODE_AF, GPIO_PULL_UP, 2u);
    encoder_timer_init(TIM2, 0xFFFFFFFFu, BOARD_CART_INVERT != 0);
    encoder_timer_init(TIM4, 0xFFFFu, BOARD_PEND_INVERT != 0);
    pend_accumulated = 0;
    pend_last_raw = 0u;
}

void encoders_poll(void)
{
    uint16_t raw = (uint16_t)TIM4->CNT;
    pend_accumulated += (int16_t)(uint16_t)(raw - pend_last_raw);
    pend_last_raw = raw;
}

int32_t hal_cart_counts(void)
{
    return (int32_t)TIM2->CNT;
}

int32_t hal_pend_counts(void)
{
    encoders_poll();
    return pend_accumulated;
}

void hal_zero_encoders(void)
{
    TIM2->CNT = 0u;
    pend_last_raw = (uint16_t)TIM4->CNT;    /* zero relative to the count now: no edge lost */
    pend_accumulated = 0;
}
