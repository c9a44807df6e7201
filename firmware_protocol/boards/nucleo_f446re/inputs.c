/* inputs.c: the rig's fault inputs and analogue readings.
 * Switch inputs are active-low with pull-ups: the e-stop chain, both end
 * switches and the thermostat are normally-closed contacts to ground, so a
 * pressed switch and a broken wire both read high = stop. The bridge's fault
 * output is open drain, low = fault.
 * The ADC converts bus voltage and motor current as an injected pair, over
 * and over in the background (480-cycle samples, ~44 us a pair); inputs_poll
 * picks each result up and filters it, so no HAL call ever waits. */
#include "board.h"
#include "board_config.h"
#include "driver.h"
#include "driver_hal.h"

enum {
    FAULT_ESTOP_INPUT = 4u, FAULT_OVERCURRENT = 8u, FAULT_CART_LIMIT = 16u,
    FAULT_UNDERVOLTAGE = 64u, FAULT_OVERTEMPERATURE = 128u, FAULT_CAN_BUS = 256u,
};

#define FILTER_SHIFT 4u                       /* IIR, 1/16 a sample: ~0.7 ms */
#define ADC_FULL_SCALE 4095u
/* A bus voltage (10 mV steps) as the filter's value (ADC counts x 16), at compile time. */
#define VBUS_FILTERED_OF_10MV(v) ((uint32_t)(((uint64_t)(v) * 10u * BOARD_VBUS_DIVIDER_DEN \
    * ADC_FULL_SCALE * (1u << FILTER_SHIFT)) / ((uint64_t)BOARD_VBUS_DIVIDER_NUM * BOARD_VREF_MV)))
#define UNDERVOLTAGE_BELOW VBUS_FILTERED_OF_10MV(BOARD_UNDERVOLTAGE_10MV)
#define UNDERVOLTAGE_CLEAR_ABOVE VBUS_FILTERED_OF_10MV(BOARD_UNDERVOLTAGE_CLEAR_10MV)
#define OVERCURRENT_RELATCH_US 10000u         /* the bridge still in fault: latch it again */

static uint32_t vbus_filtered;                /* ADC counts x 16 */
static int32_t current_filtered;              /* ADC counts x 16, offset removed */
static bool have_sample;
static bool undervoltage;
static uint16_t reported_causes;
static uint32_t overcurrent_latched_us;

/* The faults this board latches itself (the e-stop input is the core's). */
static const uint16_t board_faults[] = {
    FAULT_OVERCURRENT, FAULT_CART_LIMIT, FAULT_UNDERVOLTAGE, FAULT_OVERTEMPERATURE, FAULT_CAN_BUS,
};

static void adc_start_pair(void)
{
    ADC1->CR2 |= ADC_CR2_JSWSTART;
}

void inputs_init(void)
{
    RCC->AHB1ENR |= RCC_AHB1ENR_GPIOA | RCC_AHB1ENR_GPIOB | RCC_AHB1ENR_GPIOC;
    RCC->APB2ENR |= RCC_APB2ENR_ADC1;
    (void)RCC->APB2ENR;
    gpio_configure(PIN_END_MIN, GPIO_MODE_INPUT, GPIO_PULL_UP, 0u);
    gpio_configure(PIN_END_MAX, GPIO_MODE_INPUT, GPIO_PULL_UP, 0u);
    gpio_configure(PIN_THERMOSTAT, GPIO_MODE_INPUT, GPIO_PULL_UP, 0u);
    gpio_configure(PIN_NFAULT, GPIO_MODE_INPUT, GPIO_PULL_UP, 0u);
    gpio_configure(PIN_VBUS, GPIO_MODE_ANALOG, GPIO_PULL_NONE, 0u);
    gpio_configure(PIN_IMOTOR, GPIO_MODE_ANALOG, GPIO_PULL_NONE, 0u);

    ADC_COMMON->CCR = ADC_CCR_ADCPRE_DIV4;    /* 90 MHz / 4 = 22.5 MHz (max 36) */
    ADC1->CR1 = ADC_CR1_SCAN;
    ADC1->SMPR2 = (7u << (3u * ADC_CHANNEL_VBUS)) | (7u << (3u * ADC_CHANNEL_IMOTOR));
    /* Two injected conversions (JL = 1) run JSQ3 then JSQ4 into JDR1, JDR2. */
    ADC1->JSQR = (1u << 20) | (ADC_CHANNEL_VBUS << 10) | (ADC_CHANNEL_IMOTOR << 15);
    ADC1->CR2 = ADC_CR2_ADON;
    for (volatile uint32_t i = 0; i < 200u; i++) {
    }                                         /* ADC power-up, t_STAB 3 us */
    adc_start_pair();
    for (uint32_t i = 0; i < 100000u && !have_sample; i++) {
        inputs_poll();                        /* the first pair (~44 us), so a boot reads real volts */
        iwdg_kick();
    }
}

void inputs_poll(void)
{
    if (!(ADC1->SR & ADC_SR_JEOC)) {
        return;
    }
    uint32_t vbus = ADC1->JDR[0] << FILTER_SHIFT;
    int32_t current = ((int32_t)ADC1->JDR[1] - BOARD_CURRENT_ZERO_COUNTS) * (1 << FILTER_SHIFT);
    ADC1->SR = ~ADC_SR_JEOC;
    adc_start_pair();
    if (!have_sample) {
        vbus_filtered = vbus;
        current_filtered = current;
        have_sample = true;
    } else {
        vbus_filtered = vbus_filtered + (vbus >> FILTER_SHIFT) - (vbus_filtered >> FILTER_SHIFT);
        current_filtered += (current - current_filtered) / (1 << 2);
    }
    undervoltage = undervoltage ? vbus_filtered < UNDERVOLTAGE_CLEAR_ABOVE
                                : vbus_filtered < UNDERVOLTAGE_BELOW;
}

bool hal_estop_input(void)
{
    return pin_is_high(PIN_ESTOP);
}

static bool end_switch_open(void)
{
    return pin_is_high(PIN_END_MIN) || pin_is_high(PIN_END_MAX);
}

static bool bridge_fault(void)
{
    return !pin_is_high(PIN_NFAULT);
}

bool hal_fault_cause_active(uint16_t flag)
{
    switch (flag) {
    case FAULT_ESTOP_INPUT: return hal_estop_input();
    case FAULT_OVERCURRENT: return bridge_fault();
    case FAULT_CART_LIMIT: return end_switch_open();
    case FAULT_UNDERVOLTAGE: return undervoltage || !have_sample;
    case FAULT_OVERTEMPERATURE: return pin_is_high(PIN_THERMOSTAT);
    case FAULT_CAN_BUS: return link_fault_active();
    default: return false;
    }
}

void hal_power_readings(uint16_t *bus_voltage_10mv, int16_t *motor_current_ma)
{
    uint32_t pin_100uv = vbus_filtered * (BOARD_VREF_MV * 10u) / (ADC_FULL_SCALE << FILTER_SHIFT);
    uint32_t bus = pin_100uv * BOARD_VBUS_DIVIDER_NUM / (BOARD_VBUS_DIVIDER_DEN * 100u);
    int32_t ma = current_filtered / (1 << FILTER_SHIFT) * BOARD_CURRENT_UA_PER_COUNT / 1000;
    *bus_voltage_10mv = (uint16_t)(bus > 0xFFFFu ? 0xFFFFu : bus);
    *motor_current_ma = (int16_t)(ma > 32767 ? 32767 : ma < -32768 ? -32768 : ma);
}

/* Latch every board fault whose cause appeared since the last pass (at boot:
 * every cause already present). Level causes stay latched through RESET_FAULT
 * by hal_fault_cause_active; the bridge's fault is an event, so while the
 * bridge still reports it, it is latched again every 10 ms. The e-stop input
 * is the core's own (driver_poll reads hal_estop_input). */
void inputs_latch_faults(struct driver *d, uint32_t now_us)
{
    uint16_t active = 0u;
    active |= end_switch_open() ? FAULT_CART_LIMIT : 0u;
    active |= hal_fault_cause_active(FAULT_UNDERVOLTAGE) ? FAULT_UNDERVOLTAGE : 0u;
    active |= pin_is_high(PIN_THERMOSTAT) ? FAULT_OVERTEMPERATURE : 0u;
    active |= link_fault_active() ? FAULT_CAN_BUS : 0u;
    active |= bridge_fault() ? FAULT_OVERCURRENT : 0u;
    uint16_t appeared = (uint16_t)(active & ~reported_causes);
    if ((active & FAULT_OVERCURRENT) && now_us - overcurrent_latched_us >= OVERCURRENT_RELATCH_US) {
        appeared |= FAULT_OVERCURRENT;
    }
    reported_causes = active;
    for (unsigned i = 0; i < sizeof board_faults / sizeof board_faults[0]; i++) {
        if (appeared & board_faults[i]) {
            if (board_faults[i] == FAULT_OVERCURRENT) {
                overcurrent_latched_us = now_us;
            }
            driver_latch(d, board_faults[i], now_us);
        }
    }
}
