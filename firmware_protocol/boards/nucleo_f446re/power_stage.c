/* power_stage.c: the H-bridge, sign-magnitude: PWM (TIM1_CH1, 20 kHz) sets the
 * magnitude, DIR the sign, EN switches the bridge on (low: every switch off,
 * the motor coasts), BRAKE with EN shorts the winding (dynamic braking).
 * EN, PWM and BRAKE have pull-downs at the bridge, so a reset, an unflashed or
 * unpowered Nucleo, or a broken wire coasts.
 * The e-stop chain also feeds TIM1's break input: an open chain clears the
 * PWM output in hardware, whatever the firmware is doing. */
#include "board.h"
#include "board_config.h"
#include "driver_hal.h"

#define PWM_PERIOD_TICKS (BOARD_APB2_TIMER_HZ / BOARD_PWM_HZ)            /* 9000 */
#define PWM_MAX_TICKS (PWM_PERIOD_TICKS * BOARD_PWM_MAX_PERMILLE / 1000u)

enum { STAGE_COAST = 0, STAGE_BRAKE = 1, STAGE_DRIVE = 2 };

/* The one place force becomes duty: |F| / F(100 %), clamped. */
static uint32_t duty_ticks_of(int16_t force_mn)
{
    uint32_t magnitude = (uint32_t)(force_mn < 0 ? -(int32_t)force_mn : (int32_t)force_mn);
    uint32_t ticks = magnitude * PWM_PERIOD_TICKS / BOARD_FORCE_AT_FULL_DUTY_MN;
    return ticks > PWM_MAX_TICKS ? PWM_MAX_TICKS : ticks;
}

/* No globals: this runs before .data/.bss exist and inside fault handlers. */
void power_stage_safe(void)
{
    RCC->AHB1ENR |= RCC_AHB1ENR_GPIOA | RCC_AHB1ENR_GPIOB;
    (void)RCC->AHB1ENR;
    if (RCC->APB2ENR & RCC_APB2ENR_TIM1) {
        TIM1->CCR1 = 0u;
        TIM1->BDTR &= ~TIM_BDTR_MOE;        /* PWM pin to its idle level, low */
    }
    pin_output(PIN_EN, false);
    pin_output(PIN_BRAKE, false);
    pin_output(PIN_DIR, false);
    if (!(RCC->APB2ENR & RCC_APB2ENR_TIM1)) {
        pin_output(PIN_PWM, false);          /* until TIM1 owns it */
    }
}

void power_stage_init(void)
{
    power_stage_safe();
    RCC->APB2ENR |= RCC_APB2ENR_TIM1;
    (void)RCC->APB2ENR;
    TIM1->CR1 = 0u;
    TIM1->PSC = 0u;
    TIM1->ARR = PWM_PERIOD_TICKS - 1u;
    TIM1->CCR1 = 0u;
    TIM1->CCMR1 = TIM_CCMR1_OC1M_PWM1 | TIM_CCMR1_OC1PE;
    TIM1->CCER = TIM_CCER_CC1E;
    TIM1->CR2 = 0u;                          /* OIS1 = 0: idle level low */
    /* Off-state selection: with MOE = 0 the pin is driven to its idle level;
     * break input active high (the e-stop chain open pulls it up). */
    TIM1->BDTR = TIM_BDTR_OSSI | TIM_BDTR_OSSR | TIM_BDTR_BKE | TIM_BDTR_BKP;
    TIM1->EGR = TIM_EGR_UG;
    TIM1->CR1 = TIM_CR1_ARPE | TIM_CR1_CEN;
    gpio_configure(PIN_PWM, GPIO_MODE_AF, GPIO_PULL_NONE, 1u);
    gpio_configure(PIN_ESTOP, GPIO_MODE_AF, GPIO_PULL_UP, 1u);  /* TIM1_BKIN; IDR still reads it */
}

void hal_power_stage(uint8_t mode, int16_t force_mn)
{
    if (mode == STAGE_DRIVE) {
        pin_write(PIN_BRAKE, false);
        pin_write(PIN_DIR, force_mn < 0);
        TIM1->CCR1 = duty_ticks_of(force_mn);
        TIM1->BDTR |= TIM_BDTR_MOE;          /* refused by the hardware while the break is active */
        pin_write(PIN_EN, true);
    } else if (mode == STAGE_BRAKE) {
        TIM1->CCR1 = 0u;
        pin_write(PIN_BRAKE, true);
        pin_write(PIN_EN, true);
    } else {                                 /* COAST, and any mode this board does not know */
        TIM1->CCR1 = 0u;
        TIM1->BDTR &= ~TIM_BDTR_MOE;
        pin_write(PIN_EN, false);
        pin_write(PIN_BRAKE, false);
    }
}
