/* link_can.c: the protocol on bxCAN (CAN1, PB8 RX / PB9 TX to a 3.3 V
 * transceiver), classical CAN 2.0A at 1 Mbit/s:
 *   45 MHz APB1 / BRP 3 = 15 MHz time quanta, 1 + 12 + 2 = 15 tq a bit,
 *   sample point 13/15 = 86.7 %, SJW 1 tq.
 * Filter bank 0, 32-bit mask mode: standard data frames whose id's node bits
 * (id >> 5) are this board's node id; nothing else reaches FIFO 0.
 * Automatic bus-off recovery (ABOM) and retransmission; TXFP sends the
 * mailboxes in request order, so VERSION_REPORT goes before ENCODER_REPORT.
 *   RX: the FIFO 0 interrupt moves frames into a 16-frame ring.
 *   TX: hal_send_frame queues into a 16-frame ring and pends the TX
 *       interrupt, which alone loads the three mailboxes. */
#include "board.h"
#include "board_config.h"
#include "driver_hal.h"

#define RING_FRAMES 16u                          /* a power of two */
#define CAN_IRQ_PRIORITY 1u
#define INIT_WAIT_LIMIT 100000u

struct can_frame { uint16_t id; uint8_t len; uint8_t data[8]; };

static struct can_frame rx_ring[RING_FRAMES];
static volatile uint32_t rx_head, rx_tail;       /* head: interrupt; tail: main loop */
static struct can_frame tx_ring[RING_FRAMES];
static volatile uint32_t tx_head, tx_tail;       /* head: main loop; tail: interrupt */
static volatile uint32_t rx_dropped;             /* ring or FIFO overrun, for a debugger */

static bool wait_msr_inak(bool set)
{
    for (uint32_t i = 0; i < INIT_WAIT_LIMIT; i++) {
        if (((CAN1->MSR & CAN_MSR_INAK) != 0u) == set) {
            return true;
        }
        iwdg_kick();
    }
    return false;
}

void link_init(void)
{
    RCC->AHB1ENR |= RCC_AHB1ENR_GPIOB;
    RCC->APB1ENR |= RCC_APB1ENR_CAN1;
    (void)RCC->APB1ENR;
    gpio_configure(PIN_CAN_RX, GPIO_MODE_AF, GPIO_PULL_UP, 9u);
    gpio_configure(PIN_CAN_TX, GPIO_MODE_AF, GPIO_PULL_NONE, 9u);

    CAN1->MCR = CAN_MCR_INRQ;                    /* out of sleep, into initialisation */
    (void)wait_msr_inak(true);
    CAN1->MCR = CAN_MCR_INRQ | CAN_MCR_ABOM | CAN_MCR_TXFP;
    CAN1->BTR = (0u << 24)                       /* SJW 1 tq */
              | (1u << 20)                       /* BS2 2 tq */
              | (11u << 16)                      /* BS1 12 tq */
              | (BOARD_APB1_HZ / (15u * BOARD_CAN_BITRATE) - 1u);   /* BRP 3 */

    CAN1->FMR |= CAN_FMR_FINIT;
    CAN1->FA1R &= ~1u;
    CAN1->FM1R &= ~1u;                           /* mask mode */
    CAN1->FS1R |= 1u;                            /* one 32-bit filter */
    CAN1->FFA1R &= ~1u;                          /* to FIFO 0 */
    CAN1->FB[0].FR1 = (uint32_t)(BOARD_NODE_ID << 5) << 21;           /* IDE = RTR = 0 */
    CAN1->FB[0].FR2 = (0x7E0u << 21) | CAN_RIR_IDE | CAN_RIR_RTR;     /* node bits, IDE, RTR */
    CAN1->FA1R |= 1u;
    CAN1->FMR &= ~CAN_FMR_FINIT;

    CAN1->IER = CAN_IER_FMPIE0 | CAN_IER_TMEIE;
    nvic_enable(IRQ_CAN1_RX0, CAN_IRQ_PRIORITY);
    nvic_enable(IRQ_CAN1_TX, CAN_IRQ_PRIORITY);
    CAN1->MCR &= ~CAN_MCR_INRQ;                  /* joins after 11 recessive bits */
    (void)wait_msr_inak(false);                  /* no bus: stays in init, link_fault_active says so */
}

void CAN1_RX0_IRQHandler(void)
{
    while (CAN1->RF0R & CAN_RF0R_FMP0) {
        struct can_rx_fifo *mb = &CAN1->RX[0];
        uint32_t head = rx_head;
        if (((head + 1u) & (RING_FRAMES - 1u)) != rx_tail) {
            struct can_frame *f = &rx_ring[head];
            uint32_t low = mb->RDLR, high = mb->RDHR;
            f->id = (uint16_t)(mb->RIR >> 21);
            f->len = (uint8_t)((mb->RDTR & 0xFu) > 8u ? 8u : (mb->RDTR & 0xFu));
            for (unsigned i = 0; i < 4u; i++) {
                f->data[i] = (uint8_t)(low >> (8u * i));
                f->data[4u + i] = (uint8_t)(high >> (8u * i));
            }
            __asm__ volatile ("" ::: "memory");
            rx_head = (head + 1u) & (RING_FRAMES - 1u);
        } else {
            rx_dropped++;
        }
        CAN1->RF0R = CAN_RF0R_RFOM0;             /* release the FIFO slot */
    }
    if (CAN1->RF0R & CAN_RF0R_FOVR0) {
        CAN1->RF0R = CAN_RF0R_FOVR0;
        rx_dropped++;
    }
}

void CAN1_TX_IRQHandler(void)
{
    CAN1->TSR = CAN_TSR_RQCP0 | CAN_TSR_RQCP1 | CAN_TSR_RQCP2;   /* acknowledge */
    for (unsigned box = 0; box < 3u && tx_tail != tx_head; box++) {
        if (!(CAN1->TSR & (CAN_TSR_TME0 << box))) {
            continue;
        }
        __asm__ volatile ("" ::: "memory");
        const struct can_frame *f = &tx_ring[tx_tail];
        struct can_tx_mailbox *mb = &CAN1->TX[box];
        mb->TDTR = f->len;
        mb->TDLR = (uint32_t)f->data[0] | (uint32_t)f->data[1] << 8 | (uint32_t)f->data[2] << 16
                 | (uint32_t)f->data[3] << 24;
        mb->TDHR = (uint32_t)f->data[4] | (uint32_t)f->data[5] << 8 | (uint32_t)f->data[6] << 16
                 | (uint32_t)f->data[7] << 24;
        mb->TIR = ((uint32_t)f->id << 21) | CAN_TIR_TXRQ;
        tx_tail = (tx_tail + 1u) & (RING_FRAMES - 1u);
    }
}

bool link_receive(uint16_t *id, uint8_t *data, uint8_t *len)
{
    uint32_t tail = rx_tail;
    if (tail == rx_head) {
        return false;
    }
    __asm__ volatile ("" ::: "memory");
    const struct can_frame *f = &rx_ring[tail];
    *id = f->id;
    *len = f->len;
    for (unsigned i = 0; i < 8u; i++) {
        data[i] = f->data[i];
    }
    rx_tail = (tail + 1u) & (RING_FRAMES - 1u);
    return true;
}

/* Error passive, bus-off, or never joined a bus: the CAN_BUS fault's cause. */
bool link_fault_active(void)
{
    return (CAN1->ESR & (CAN_ESR_EPVF | CAN_ESR_BOFF)) != 0u || (CAN1->MSR & CAN_MSR_INAK) != 0u;
}

bool hal_send_frame(uint16_t id, const uint8_t *data, uint8_t len)
{
    uint32_t head = tx_head;
    uint32_t next = (head + 1u) & (RING_FRAMES - 1u);
    if (next == tx_tail || len > 8u) {
        return false;
    }
    struct can_frame *f = &tx_ring[head];
    f->id = (uint16_t)(id & 0x7FFu);
    f->len = len;
    for (unsigned i = 0; i < 8u; i++) {
        f->data[i] = i < len ? data[i] : 0u;
    }
    __asm__ volatile ("" ::: "memory");
    tx_head = next;
    nvic_set_pending(IRQ_CAN1_TX);               /* the interrupt loads a free mailbox */
    return true;
}
