/* iwdg.c: the independent watchdog (LSI-clocked, survives a stopped main
 * clock). Started before the clocks are set up, kicked by the main loop (and
 * by the bounded start-up waits), never by an interrupt: only a loop that
 * runs keeps it quiet. Not frozen under a debugger, so a halted core resets
 * within ~10 ms and the bridge coasts (debug with the motor supply off). */
#include "board.h"
#include "board_config.h"

static bool last_reset_by_iwdg;

void iwdg_start(void)
{
    last_reset_by_iwdg = (RCC->CSR & RCC_CSR_IWDGRSTF) != 0u;
    RCC->CSR |= RCC_CSR_RMVF;               /* clear the reset flags for the next boot */
    IWDG->KR = 0xCCCCu;                     /* start (switches the LSI on) */
    IWDG->KR = 0x5555u;                     /* unlock PR and RLR */
    IWDG->PR = BOARD_IWDG_PRESCALER_CODE;
    IWDG->RLR = BOARD_IWDG_RELOAD;
    IWDG->KR = 0xAAAAu;                     /* reload */
}

void iwdg_kick(void)
{
    IWDG->KR = 0xAAAAu;
}

bool iwdg_caused_last_reset(void)
{
    return last_reset_by_iwdg;
}
