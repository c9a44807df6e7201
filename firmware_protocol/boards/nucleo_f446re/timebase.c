/* timebase.c: hal_now_us. TIM5 is one of the F446's two 32-bit timers: at
 * 90 MHz / 90 it counts microseconds and wraps at 2^32 by itself, so a read
 * is one load, atomic, with no interrupt and no software extension. */
#include "board.h"
#include "board_config.h"
#include "driver_hal.h"

void timebase_init(void)
{
    RCC->APB1ENR |= RCC_APB1ENR_TIM5;
    (void)RCC->APB1ENR;
    TIM5->PSC = BOARD_APB1_TIMER_HZ / 1000000u - 1u;
    TIM5->ARR = 0xFFFFFFFFu;
    TIM5->EGR = TIM_EGR_UG;                 /* load the prescaler now */
    TIM5->CNT = 0u;
    TIM5->CR1 = TIM_CR1_CEN;
}

uint32_t hal_now_us(void)
{
    return TIM5->CNT;
}
