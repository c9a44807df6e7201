/* stm32f446.h: the few STM32F446 registers this board uses, written from the
 * reference manual (RM0390) register maps: no vendor CMSIS or HAL (Debian ships
 * no STM32 device header package). Only the peripherals and bits the board
 * touches are named; every struct mirrors its peripheral's offsets exactly. */
#ifndef STM32F446_H
#define STM32F446_H

#include <stdint.h>

#define REG volatile uint32_t

/* ---- RCC (0x4002 3800) ---- */
struct rcc_regs {
    REG CR, PLLCFGR, CFGR, CIR, AHB1RSTR, AHB2RSTR, AHB3RSTR, RES0;
    REG APB1RSTR, APB2RSTR, RES1[2];
    REG AHB1ENR, AHB2ENR, AHB3ENR, RES2;
    REG APB1ENR, APB2ENR, RES3[2];
    REG AHB1LPENR, AHB2LPENR, AHB3LPENR, RES4;
    REG APB1LPENR, APB2LPENR, RES5[2];
    REG BDCR, CSR;
};
#define RCC ((struct rcc_regs *)0x40023800u)
#define RCC_CR_HSION      (1u << 0)
#define RCC_CR_HSIRDY     (1u << 1)
#define RCC_CR_HSEON      (1u << 16)
#define RCC_CR_HSERDY     (1u << 17)
#define RCC_CR_HSEBYP     (1u << 18)
#define RCC_CR_CSSON      (1u << 19)
#define RCC_CR_PLLON      (1u << 24)
#define RCC_CR_PLLRDY     (1u << 25)
#define RCC_PLLCFGR_SRC_HSE (1u << 22)
#define RCC_CFGR_SW_PLL   (2u << 0)
#define RCC_CFGR_SWS_MASK (3u << 2)
#define RCC_CFGR_SWS_PLL  (2u << 2)
#define RCC_CIR_CSSC      (1u << 23)
#define RCC_CSR_LSION     (1u << 0)
#define RCC_CSR_RMVF      (1u << 24)
#define RCC_CSR_IWDGRSTF  (1u << 29)
#define RCC_AHB1ENR_GPIOA (1u << 0)
#define RCC_AHB1ENR_GPIOB (1u << 1)
#define RCC_AHB1ENR_GPIOC (1u << 2)
#define RCC_AHB1ENR_DMA1  (1u << 21)
#define RCC_APB1ENR_TIM2  (1u << 0)
#define RCC_APB1ENR_TIM4  (1u << 2)
#define RCC_APB1ENR_TIM5  (1u << 3)
#define RCC_APB1ENR_USART2 (1u << 17)
#define RCC_APB1ENR_CAN1  (1u << 25)
#define RCC_APB1ENR_PWR   (1u << 28)
#define RCC_APB2ENR_TIM1  (1u << 0)
#define RCC_APB2ENR_ADC1  (1u << 8)

/* ---- PWR (0x4000 7000): voltage scale and over-drive for 180 MHz ---- */
struct pwr_regs { REG CR, CSR; };
#define PWR ((struct pwr_regs *)0x40007000u)
#define PWR_CR_VOS_SCALE1 (3u << 14)
#define PWR_CR_ODEN       (1u << 16)
#define PWR_CR_ODSWEN     (1u << 17)
#define PWR_CSR_ODRDY     (1u << 16)
#define PWR_CSR_ODSWRDY   (1u << 17)

/* ---- FLASH interface (0x4002 3C00) ---- */
struct flash_regs { REG ACR, KEYR, OPTKEYR, SR, CR, OPTCR; };
#define FLASH_R ((struct flash_regs *)0x40023C00u)
#define FLASH_ACR_PRFTEN  (1u << 8)
#define FLASH_ACR_ICEN    (1u << 9)
#define FLASH_ACR_DCEN    (1u << 10)

/* ---- GPIO ---- */
struct gpio_regs { REG MODER, OTYPER, OSPEEDR, PUPDR, IDR, ODR, BSRR, LCKR, AFR[2]; };
#define GPIOA ((struct gpio_regs *)0x40020000u)
#define GPIOB ((struct gpio_regs *)0x40020400u)
#define GPIOC ((struct gpio_regs *)0x40020800u)
#define GPIO_MODE_INPUT  0u
#define GPIO_MODE_OUTPUT 1u
#define GPIO_MODE_AF     2u
#define GPIO_MODE_ANALOG 3u
#define GPIO_PULL_NONE   0u
#define GPIO_PULL_UP     1u

/* ---- Timers: one layout for TIM1 (advanced) and TIM2..TIM5 (general) ---- */
struct tim_regs {
    REG CR1, CR2, SMCR, DIER, SR, EGR, CCMR1, CCMR2, CCER, CNT, PSC, ARR, RCR;
    REG CCR1, CCR2, CCR3, CCR4, BDTR, DCR, DMAR, OR;
};
#define TIM1 ((struct tim_regs *)0x40010000u)
#define TIM2 ((struct tim_regs *)0x40000000u)
#define TIM4 ((struct tim_regs *)0x40000800u)
#define TIM5 ((struct tim_regs *)0x40000C00u)
#define TIM_CR1_CEN       (1u << 0)
#define TIM_CR1_ARPE      (1u << 7)
#define TIM_EGR_UG        (1u << 0)
#define TIM_SMCR_SMS_ENC3 (3u << 0)          /* encoder mode 3: count both edges of TI1 and TI2 */
#define TIM_CCMR1_CC1S_TI1 (1u << 0)
#define TIM_CCMR1_CC2S_TI2 (1u << 8)
#define TIM_CCMR1_IC1F(n) ((uint32_t)(n) << 4)
#define TIM_CCMR1_IC2F(n) ((uint32_t)(n) << 12)
#define TIM_CCMR1_OC1PE   (1u << 3)
#define TIM_CCMR1_OC1M_PWM1 (6u << 4)
#define TIM_CCER_CC1E     (1u << 0)
#define TIM_CCER_CC1P     (1u << 1)
#define TIM_CCER_CC2E     (1u << 4)
#define TIM_BDTR_OSSI     (1u << 10)
#define TIM_BDTR_OSSR     (1u << 11)
#define TIM_BDTR_BKE      (1u << 12)
#define TIM_BDTR_BKP      (1u << 13)
#define TIM_BDTR_MOE      (1u << 15)
#define TIM_SR_BIF        (1u << 7)

/* ---- USART (F4 layout) ---- */
struct usart_regs { REG SR, DR, BRR, CR1, CR2, CR3, GTPR; };
#define USART2 ((struct usart_regs *)0x40004400u)
#define USART_SR_ORE      (1u << 3)
#define USART_SR_TXE      (1u << 7)
#define USART_CR1_RE      (1u << 2)
#define USART_CR1_TE      (1u << 3)
#define USART_CR1_TXEIE   (1u << 7)
#define USART_CR1_UE      (1u << 13)
#define USART_CR3_DMAR    (1u << 6)

/* ---- DMA (F4: 8 streams per controller) ---- */
struct dma_stream_regs { REG CR, NDTR, PAR, M0AR, M1AR, FCR; };
struct dma_regs { REG LISR, HISR, LIFCR, HIFCR; struct dma_stream_regs S[8]; };
#define DMA1 ((struct dma_regs *)0x40026000u)
#define DMA_SCR_EN        (1u << 0)
#define DMA_SCR_CIRC      (1u << 8)
#define DMA_SCR_MINC      (1u << 10)
#define DMA_SCR_PL_HIGH   (2u << 16)
#define DMA_SCR_CHSEL(n)  ((uint32_t)(n) << 25)

/* ---- bxCAN ---- */
struct can_tx_mailbox { REG TIR, TDTR, TDLR, TDHR; };
struct can_rx_fifo { REG RIR, RDTR, RDLR, RDHR; };
struct can_filter_bank { REG FR1, FR2; };
struct can_regs {
    REG MCR, MSR, TSR, RF0R, RF1R, IER, ESR, BTR;
    REG RES0[88];
    struct can_tx_mailbox TX[3];
    struct can_rx_fifo RX[2];
    REG RES1[12];
    REG FMR, FM1R, RES2, FS1R, RES3, FFA1R, RES4, FA1R, RES5[8];
    struct can_filter_bank FB[28];
};
#define CAN1 ((struct can_regs *)0x40006400u)
#define CAN_MCR_INRQ      (1u << 0)
#define CAN_MCR_SLEEP     (1u << 1)
#define CAN_MCR_TXFP      (1u << 2)
#define CAN_MCR_ABOM      (1u << 6)
#define CAN_MSR_INAK      (1u << 0)
#define CAN_TSR_RQCP0     (1u << 0)
#define CAN_TSR_RQCP1     (1u << 8)
#define CAN_TSR_RQCP2     (1u << 16)
#define CAN_TSR_TME0      (1u << 26)
#define CAN_RF0R_FMP0     (3u << 0)
#define CAN_RF0R_FOVR0    (1u << 4)
#define CAN_RF0R_RFOM0    (1u << 5)
#define CAN_IER_TMEIE     (1u << 0)
#define CAN_IER_FMPIE0    (1u << 1)
#define CAN_ESR_EPVF      (1u << 1)
#define CAN_ESR_BOFF      (1u << 2)
#define CAN_TIR_TXRQ      (1u << 0)
#define CAN_RIR_IDE       (1u << 2)
#define CAN_RIR_RTR       (1u << 1)
#define CAN_FMR_FINIT     (1u << 0)

/* ---- ADC1 and the ADC common block ---- */
struct adc_regs {
    REG SR, CR1, CR2, SMPR1, SMPR2, JOFR[4], HTR, LTR, SQR1, SQR2, SQR3, JSQR, JDR[4], DR;
};
struct adc_common_regs { REG CSR, CCR, CDR; };
#define ADC1 ((struct adc_regs *)0x40012000u)
#define ADC_COMMON ((struct adc_common_regs *)0x40012300u)
#define ADC_SR_JEOC       (1u << 2)
#define ADC_CR1_SCAN      (1u << 8)
#define ADC_CR2_ADON      (1u << 0)
#define ADC_CR2_JSWSTART  (1u << 22)
#define ADC_CCR_ADCPRE_DIV4 (1u << 16)

/* ---- IWDG (0x4000 3000) ---- */
struct iwdg_regs { REG KR, PR, RLR, SR; };
#define IWDG ((struct iwdg_regs *)0x40003000u)

/* ---- Cortex-M4 core: NVIC, SCB, FPU access ---- */
#define NVIC_ISER ((REG *)0xE000E100u)
#define NVIC_ISPR ((REG *)0xE000E200u)
#define NVIC_IPR  ((volatile uint8_t *)0xE000E400u)
#define SCB_VTOR  (*(REG *)0xE000ED08u)
#define SCB_AIRCR (*(REG *)0xE000ED0Cu)
#define SCB_CPACR (*(REG *)0xE000ED88u)
#define SCB_AIRCR_RESET   ((0x5FAu << 16) | (1u << 2))   /* VECTKEY | SYSRESETREQ */

/* IRQ numbers (RM0390 vector table) of the interrupts this board enables. */
enum irq_number {
    IRQ_CAN1_TX = 19,
    IRQ_CAN1_RX0 = 20,
    IRQ_USART2 = 38,
};
#define IRQ_COUNT 97u                               /* STM32F446: IRQ 0..96 */

static inline void nvic_enable(enum irq_number irq, uint8_t priority)
{
    NVIC_IPR[irq] = (uint8_t)(priority << 4);       /* 4 priority bits, in the top nibble */
    NVIC_ISER[(uint32_t)irq >> 5] = 1u << ((uint32_t)irq & 31u);
}

static inline void nvic_set_pending(enum irq_number irq)
{
    NVIC_ISPR[(uint32_t)irq >> 5] = 1u << ((uint32_t)irq & 31u);
}

static inline uint32_t irq_save(void)
{
    uint32_t primask;
    __asm__ volatile ("mrs %0, primask\n\tcpsid i" : "=r"(primask) :: "memory");
    return primask;
}

static inline void irq_restore(uint32_t primask)
{
    __asm__ volatile ("msr primask, %0" :: "r"(primask) : "memory");
}

/* Set one pin's mode, pull and alternate function (read-modify-write of its fields). */
static inline void gpio_configure(struct gpio_regs *port, unsigned pin, uint32_t mode,
                                  uint32_t pull, uint32_t af)
{
    port->AFR[pin >> 3] = (port->AFR[pin >> 3] & ~(0xFu << ((pin & 7u) * 4u))) | (af << ((pin & 7u) * 4u));
    port->PUPDR = (port->PUPDR & ~(3u << (pin * 2u))) | (pull << (pin * 2u));
    port->MODER = (port->MODER & ~(3u << (pin * 2u))) | (mode << (pin * 2u));
}

#endif
