/* startup.c: the vector table at 0x0800 0000, the reset handler (FPU on,
 * .data copied, .bss zeroed, then main) and the fault handlers. Every fault or
 * unexpected interrupt stops the bridge and resets the MCU: the host sees the
 * reboot's VERSION_REPORT, and the driver comes back IDLE. */
#include <stdint.h>
#include <string.h>

#include "board.h"

extern uint32_t _estack;                    /* linker script: top of RAM */
extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss;

int main(void);
void Reset_Handler(void);
void Default_Handler(void);
void HardFault_Handler(void);

/* The board's interrupt handlers; a link that does not use one leaves it here. */
void CAN1_TX_IRQHandler(void) __attribute__((weak, alias("Default_Handler")));
void CAN1_RX0_IRQHandler(void) __attribute__((weak, alias("Default_Handler")));
void USART2_IRQHandler(void) __attribute__((weak, alias("Default_Handler")));

/* Cortex-M4 system exceptions, then the STM32F446's 97 IRQs (RM0390). */
__attribute__((section(".isr_vector"), used))
const uintptr_t vector_table[16u + IRQ_COUNT] = {
    (uintptr_t)&_estack,
    (uintptr_t)&Reset_Handler,
    (uintptr_t)&Default_Handler,            /* NMI: clock security system (HSE lost) */
    (uintptr_t)&HardFault_Handler,
    (uintptr_t)&Default_Handler,            /* MemManage */
    (uintptr_t)&Default_Handler,            /* BusFault */
    (uintptr_t)&Default_Handler,            /* UsageFault */
    0u, 0u, 0u, 0u,
    (uintptr_t)&Default_Handler,            /* SVCall */
    (uintptr_t)&Default_Handler,            /* DebugMonitor */
    0u,
    (uintptr_t)&Default_Handler,            /* PendSV */
    (uintptr_t)&Default_Handler,            /* SysTick */
    (uintptr_t)&Default_Handler, /* IRQ 0 */
    (uintptr_t)&Default_Handler, /* IRQ 1 */
    (uintptr_t)&Default_Handler, /* IRQ 2 */
    (uintptr_t)&Default_Handler, /* IRQ 3 */
    (uintptr_t)&Default_Handler, /* IRQ 4 */
    (uintptr_t)&Default_Handler, /* IRQ 5 */
    (uintptr_t)&Default_Handler, /* IRQ 6 */
    (uintptr_t)&Default_Handler, /* IRQ 7 */
    (uintptr_t)&Default_Handler, /* IRQ 8 */
    (uintptr_t)&Default_Handler, /* IRQ 9 */
    (uintptr_t)&Default_Handler, /* IRQ 10 */
    (uintptr_t)&Default_Handler, /* IRQ 11 */
    (uintptr_t)&Default_Handler, /* IRQ 12 */
    (uintptr_t)&Default_Handler, /* IRQ 13 */
    (uintptr_t)&Default_Handler, /* IRQ 14 */
    (uintptr_t)&Default_Handler, /* IRQ 15 */
    (uintptr_t)&Default_Handler, /* IRQ 16 */
    (uintptr_t)&Default_Handler, /* IRQ 17 */
    (uintptr_t)&Default_Handler, /* IRQ 18 */
    (uintptr_t)&CAN1_TX_IRQHandler, /* IRQ 19 */
    (uintptr_t)&CAN1_RX0_IRQHandler, /* IRQ 20 */
    (uintptr_t)&Default_Handler, /* IRQ 21 */
    (uintptr_t)&Default_Handler, /* IRQ 22 */
    (uintptr_t)&Default_Handler, /* IRQ 23 */
    (uintptr_t)&Default_Handler, /* IRQ 24 */
    (uintptr_t)&Default_Handler, /* IRQ 25 */
    (uintptr_t)&Default_Handler, /* IRQ 26 */
    (uintptr_t)&Default_Handler, /* IRQ 27 */
    (uintptr_t)&Default_Handler, /* IRQ 28 */
    (uintptr_t)&Default_Handler, /* IRQ 29 */
    (uintptr_t)&Default_Handler, /* IRQ 30 */
    (uintptr_t)&Default_Handler, /* IRQ 31 */
    (uintptr_t)&Default_Handler, /* IRQ 32 */
    (uintptr_t)&Default_Handler, /* IRQ 33 */
    (uintptr_t)&Default_Handler, /* IRQ 34 */
    (uintptr_t)&Default_Handler, /* IRQ 35 */
    (uintptr_t)&Default_Handler, /* IRQ 36 */
    (uintptr_t)&Default_Handler, /* IRQ 37 */
    (uintptr_t)&USART2_IRQHandler, /* IRQ 38 */
    (uintptr_t)&Default_Handler, /* IRQ 39 */
    (uintptr_t)&Default_Handler, /* IRQ 40 */
    (uintptr_t)&Default_Handler, /* IRQ 41 */
    (uintptr_t)&Default_Handler, /* IRQ 42 */
    (uintptr_t)&Default_Handler, /* IRQ 43 */
    (uintptr_t)&Default_Handler, /* IRQ 44 */
    (uintptr_t)&Default_Handler, /* IRQ 45 */
    (uintptr_t)&Default_Handler, /* IRQ 46 */
    (uintptr_t)&Default_Handler, /* IRQ 47 */
    (uintptr_t)&Default_Handler, /* IRQ 48 */
    (uintptr_t)&Default_Handler, /* IRQ 49 */
    (uintptr_t)&Default_Handler, /* IRQ 50 */
    (uintptr_t)&Default_Handler, /* IRQ 51 */
    (uintptr_t)&Default_Handler, /* IRQ 52 */
    (uintptr_t)&Default_Handler, /* IRQ 53 */
    (uintptr_t)&Default_Handler, /* IRQ 54 */
    (uintptr_t)&Default_Handler, /* IRQ 55 */
    (uintptr_t)&Default_Handler, /* IRQ 56 */
    (uintptr_t)&Default_Handler, /* IRQ 57 */
    (uintptr_t)&Default_Handler, /* IRQ 58 */
    (uintptr_t)&Default_Handler, /* IRQ 59 */
    (uintptr_t)&Default_Handler, /* IRQ 60 */
    (uintptr_t)&Default_Handler, /* IRQ 61 */
    (uintptr_t)&Default_Handler, /* IRQ 62 */
    (uintptr_t)&Default_Handler, /* IRQ 63 */
    (uintptr_t)&Default_Handler, /* IRQ 64 */
    (uintptr_t)&Default_Handler, /* IRQ 65 */
    (uintptr_t)&Default_Handler, /* IRQ 66 */
    (uintptr_t)&Default_Handler, /* IRQ 67 */
    (uintptr_t)&Default_Handler, /* IRQ 68 */
    (uintptr_t)&Default_Handler, /* IRQ 69 */
    (uintptr_t)&Default_Handler, /* IRQ 70 */
    (uintptr_t)&Default_Handler, /* IRQ 71 */
    (uintptr_t)&Default_Handler, /* IRQ 72 */
    (uintptr_t)&Default_Handler, /* IRQ 73 */
    (uintptr_t)&Default_Handler, /* IRQ 74 */
    (uintptr_t)&Default_Handler, /* IRQ 75 */
    (uintptr_t)&Default_Handler, /* IRQ 76 */
    (uintptr_t)&Default_Handler, /* IRQ 77 */
    (uintptr_t)&Default_Handler, /* IRQ 78 */
    (uintptr_t)&Default_Handler, /* IRQ 79 */
    (uintptr_t)&Default_Handler, /* IRQ 80 */
    (uintptr_t)&Default_Handler, /* IRQ 81 */
    (uintptr_t)&Default_Handler, /* IRQ 82 */
    (uintptr_t)&Default_Handler, /* IRQ 83 */
    (uintptr_t)&Default_Handler, /* IRQ 84 */
    (uintptr_t)&Default_Handler, /* IRQ 85 */
    (uintptr_t)&Default_Handler, /* IRQ 86 */
    (uintptr_t)&Default_Handler, /* IRQ 87 */
    (uintptr_t)&Default_Handler, /* IRQ 88 */
    (uintptr_t)&Default_Handler, /* IRQ 89 */
    (uintptr_t)&Default_Handler, /* IRQ 90 */
    (uintptr_t)&Default_Handler, /* IRQ 91 */
    (uintptr_t)&Default_Handler, /* IRQ 92 */
    (uintptr_t)&Default_Handler, /* IRQ 93 */
    (uintptr_t)&Default_Handler, /* IRQ 94 */
    (uintptr_t)&Default_Handler, /* IRQ 95 */
    (uintptr_t)&Default_Handler, /* IRQ 96 */
};

void Reset_Handler(void)
{
    power_stage_safe();                     /* bridge pins driven to COAST before anything else */
    SCB_CPACR |= 0xFu << 20;                /* CP10, CP11: the FPU (code is built -mfloat-abi=hard) */
    __asm__ volatile ("dsb\n\tisb" ::: "memory");
    SCB_VTOR = (uint32_t)(uintptr_t)vector_table;
    memcpy(&_sdata, &_sidata, (size_t)((uintptr_t)&_edata - (uintptr_t)&_sdata));
    memset(&_sbss, 0, (size_t)((uintptr_t)&_ebss - (uintptr_t)&_sbss));
    (void)main();
    Default_Handler();                      /* main never returns; if it did, stop and reset */
}

/* Anything unexpected: the bridge off, then a system reset (a reboot the host detects). */
void Default_Handler(void)
{
    power_stage_safe();
    __asm__ volatile ("dsb" ::: "memory");
    SCB_AIRCR = SCB_AIRCR_RESET;
    for (;;) {
    }
}

void HardFault_Handler(void)
{
    Default_Handler();
}
