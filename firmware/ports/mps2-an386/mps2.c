#include "mps2.h"

static volatile uint32_t ms_count;

void SysTick_Handler(void);
void SysTick_Handler(void)
{
    ms_count++;
}

void mps2_uart_init(cmsdk_uart_t *u, uint32_t baud)
{
    u->bauddiv = MPS2_SYSCLK_HZ / baud;
    /* TX and RX enabled, RX interrupt on: the main loop polls, and the interrupt
     * (when the port enables it in the NVIC) only wakes it from WFI */
    u->ctrl = 0x3u | 0x8u;
}

void mps2_uart_putc(cmsdk_uart_t *u, uint8_t c)
{
    while (u->state & 0x1u) {
    }
    u->data = c;
}

int mps2_uart_getc(cmsdk_uart_t *u)
{
    if (!(u->state & 0x2u))
        return -1;
    return (int)(u->data & 0xFFu);
}

void mps2_clock_init(void)
{
    SYST_RVR = MPS2_SYSCLK_HZ / 1000u - 1u; /* 1 ms */
    SYST_CVR = 0;
    SYST_CSR = 0x7u; /* processor clock, interrupt, enable */
    while (SYST_CVR == 0u) {
        /* the first reload: until then the counter reads 0 */
    }
}

uint64_t mps2_ticks(void)
{
    uint32_t ms, val;
    do {
        ms = ms_count;
        val = SYST_CVR;
    } while (ms != ms_count);
    return (uint64_t)ms * (MPS2_SYSCLK_HZ / 1000u) + (MPS2_SYSCLK_HZ / 1000u - 1u - val);
}

uint64_t mps2_now_us(void)
{
    return mps2_ticks() / (MPS2_SYSCLK_HZ / 1000000u);
}

void mps2_puts(const char *s)
{
    while (*s)
        mps2_uart_putc(UART0, (uint8_t)*s++);
}

void mps2_put_u32(uint32_t v)
{
    char buf[11];
    int i = 10;
    buf[i] = '\0';
    do {
        buf[--i] = (char)('0' + v % 10u);
        v /= 10u;
    } while (v && i > 0);
    mps2_puts(buf + i);
}
