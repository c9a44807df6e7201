/* link_serial.c: the protocol's serial byte stream on USART2, which the
 * Nucleo wires to the ST-LINK's virtual COM port (/dev/ttyACM0 on the PC).
 * 1 Mbaud 8N1: BRR = 45 MHz / 1 MHz = 45, exact.
 *   RX: DMA1 stream 5 (channel 4) writes every byte into a 512-byte circular
 *       buffer by itself (5 ms of line at 1 Mbaud): no per-byte interrupt and
 *       no overrun while interrupts are masked. link_receive deframes what it
 *       finds (the core's serial_rx), at most 32 bytes a call.
 *   TX: hal_send_frame frames (the core's serial_encode_frame) into a 512-byte
 *       ring, whole frames or nothing; the USART2 TXE interrupt empties it. */
#include <string.h>

#include "board.h"
#include "board_config.h"
#include "driver.h"
#include "driver_hal.h"

#define RX_RING_SIZE 512u
#define TX_RING_SIZE 512u                       /* a power of two */
#define RX_BYTES_PER_CALL 32u                   /* bounds one main-loop pass */
#define FRAME_WIRE_MAX 16u                      /* 15 on the wire (docs/protocol.md) */
#define UART_IRQ_PRIORITY 1u

static uint8_t rx_ring[RX_RING_SIZE];
static uint32_t rx_read;                        /* main loop only */
static struct serial_rx deframer;

static uint8_t tx_ring[TX_RING_SIZE];
static volatile uint32_t tx_head;               /* written by the main loop */
static volatile uint32_t tx_tail;               /* written by the interrupt */

void link_init(void)
{
    RCC->AHB1ENR |= RCC_AHB1ENR_GPIOA | RCC_AHB1ENR_DMA1;
    RCC->APB1ENR |= RCC_APB1ENR_USART2;
    (void)RCC->APB1ENR;
    gpio_configure(PIN_UART_TX, GPIO_MODE_AF, GPIO_PULL_NONE, 7u);
    gpio_configure(PIN_UART_RX, GPIO_MODE_AF, GPIO_PULL_UP, 7u);
    serial_rx_init(&deframer);

    struct dma_stream_regs *rx = &DMA1->S[5];
    rx->CR = 0u;
    rx->PAR = (uint32_t)(uintptr_t)&USART2->DR;
    rx->M0AR = (uint32_t)(uintptr_t)rx_ring;
    rx->NDTR = RX_RING_SIZE;
    rx->FCR = 0u;                               /* direct mode */
    DMA1->HIFCR = 0x3Du << 6;                   /* stream 5's flags */
    rx->CR = DMA_SCR_CHSEL(4) | DMA_SCR_MINC | DMA_SCR_CIRC | DMA_SCR_PL_HIGH | DMA_SCR_EN;

    USART2->BRR = (BOARD_APB1_HZ + BOARD_UART_BAUD / 2u) / BOARD_UART_BAUD;
    USART2->CR3 = USART_CR3_DMAR;
    USART2->CR1 = USART_CR1_UE | USART_CR1_TE | USART_CR1_RE;
    nvic_enable(IRQ_USART2, UART_IRQ_PRIORITY);
}

bool link_receive(uint16_t *id, uint8_t *data, uint8_t *len)
{
    uint32_t written = RX_RING_SIZE - DMA1->S[5].NDTR;   /* the DMA's next write index */
    if (written >= RX_RING_SIZE) {
        written = 0u;                           /* NDTR reads 0 for an instant at the wrap */
    }
    __asm__ volatile ("" ::: "memory");        /* read the bytes the DMA wrote before NDTR said so */
    for (uint32_t n = 0; n < RX_BYTES_PER_CALL && rx_read != written; n++) {
        uint8_t byte = rx_ring[rx_read];
        rx_read = (rx_read + 1u) % RX_RING_SIZE;
        if (serial_rx_byte(&deframer, byte, id, data, len) && (*id >> 5) == BOARD_NODE_ID) {
            return true;
        }
    }
    return false;
}

bool link_fault_active(void)
{
    return false;                               /* a serial link has no bus state */
}

bool hal_send_frame(uint16_t id, const uint8_t *data, uint8_t len)
{
    uint8_t wire[FRAME_WIRE_MAX];
    size_t n = serial_encode_frame(id, data, len, wire, sizeof wire);
    uint32_t head = tx_head;
    uint32_t used = (head - tx_tail) & (TX_RING_SIZE - 1u);
    if (n == 0u || n > TX_RING_SIZE - 1u - used) {
        return false;
    }
    for (size_t i = 0; i < n; i++) {
        tx_ring[(head + i) & (TX_RING_SIZE - 1u)] = wire[i];
    }
    __asm__ volatile ("" ::: "memory");        /* the bytes before the index that publishes them */
    tx_head = (head + (uint32_t)n) & (TX_RING_SIZE - 1u);
    uint32_t saved = irq_save();                /* CR1 is shared with the interrupt */
    USART2->CR1 |= USART_CR1_TXEIE;
    irq_restore(saved);
    return true;
}

void USART2_IRQHandler(void)
{
    if ((USART2->SR & USART_SR_TXE) && (USART2->CR1 & USART_CR1_TXEIE)) {
        uint32_t tail = tx_tail;
        if (tail != tx_head) {
            __asm__ volatile ("" ::: "memory");
            USART2->DR = tx_ring[tail];
            tx_tail = (tail + 1u) & (TX_RING_SIZE - 1u);
        } else {
            USART2->CR1 &= ~USART_CR1_TXEIE;
        }
    }
}
