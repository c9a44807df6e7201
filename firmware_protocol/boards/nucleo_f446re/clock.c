/* clock.c: SYSCLK 180 MHz, AHB 180, APB1 45 (timers 90), APB2 90 (timers 180).
 * PLL input 2 MHz (HSE 8 MHz / 4 or HSI 16 MHz / 8), VCO 360 MHz, P = 2, Q = 8.
 * 180 MHz needs voltage scale 1, over-drive and 5 flash wait states (RM0390).
 * The HSE is the ST-LINK's 8 MHz MCO (bypass): crystal accuracy, which CAN at
 * 1 Mbit/s needs. Without it (a cut solder bridge) the HSI (+-1 %) is used
 * and the LED blinks fast; the clock security system turns a lost HSE into an
 * NMI, which stops the bridge and resets. Every wait is bounded. */
#include "board.h"
#include "board_config.h"

#define WAIT_LIMIT 200000u     /* polls, ~50 ms at 16 MHz: far beyond any start-up time */

static bool on_hse;

static bool wait_for(volatile uint32_t *reg, uint32_t mask, uint32_t value)
{
    for (uint32_t i = 0; i < WAIT_LIMIT; i++) {
        if ((*reg & mask) == value) {
            return true;
        }
        iwdg_kick();
    }
    return false;
}

void clock_init(void)
{
    RCC->APB1ENR |= RCC_APB1ENR_PWR;
    (void)RCC->APB1ENR;
    PWR->CR |= PWR_CR_VOS_SCALE1;

    RCC->CR |= RCC_CR_HSEBYP | RCC_CR_HSEON;
    on_hse = wait_for(&RCC->CR, RCC_CR_HSERDY, RCC_CR_HSERDY);
    if (!on_hse) {
        RCC->CR &= ~(RCC_CR_HSEON | RCC_CR_HSEBYP);
    }
    uint32_t pllm = on_hse ? BOARD_HSE_HZ / 2000000u : 16000000u / 2000000u;
    RCC->PLLCFGR = pllm                      /* M: 2 MHz into the VCO */
                 | (180u << 6)               /* N: VCO 360 MHz */
                 | (0u << 16)                /* P = 2: 180 MHz */
                 | (on_hse ? RCC_PLLCFGR_SRC_HSE : 0u)
                 | (8u << 24)                /* Q = 8: 45 MHz (unused) */
                 | (2u << 28);               /* R = 2 (reset value) */
    RCC->CR |= RCC_CR_PLLON;

    PWR->CR |= PWR_CR_ODEN;
    (void)wait_for(&PWR->CSR, PWR_CSR_ODRDY, PWR_CSR_ODRDY);
    PWR->CR |= PWR_CR_ODSWEN;
    (void)wait_for(&PWR->CSR, PWR_CSR_ODSWRDY, PWR_CSR_ODSWRDY);

    FLASH_R->ACR = 5u | FLASH_ACR_PRFTEN | FLASH_ACR_ICEN | FLASH_ACR_DCEN;
    RCC->CFGR = (RCC->CFGR & ~0xFCF0u)       /* HPRE /1, PPRE1 and PPRE2 cleared */
              | (5u << 10)                   /* PPRE1 /4: 45 MHz */
              | (4u << 13);                  /* PPRE2 /2: 90 MHz */
    if (!wait_for(&RCC->CR, RCC_CR_PLLRDY, RCC_CR_PLLRDY)) {
        return;                              /* stay on the 16 MHz HSI: slow, still safe */
    }
    RCC->CFGR = (RCC->CFGR & ~3u) | RCC_CFGR_SW_PLL;
    (void)wait_for(&RCC->CFGR, RCC_CFGR_SWS_MASK, RCC_CFGR_SWS_PLL);
    if (on_hse) {
        RCC->CR |= RCC_CR_CSSON;
    }
}

bool clock_on_hse(void)
{
    return on_hse;
}
