/* Cortex-M4 startup for mps2-an386: vector table, .data/.bss, then main. */
#include <stdint.h>
#include <string.h>

extern uint32_t __stack_top, __data_load, __data_start, __data_end, __bss_start, __bss_end;
int main(void);
void Reset_Handler(void);
void SysTick_Handler(void);
void Default_Handler(void);
void Uart_IRQHandler(void);

/* UART RX interrupts only wake the main loop from WFI (it reads the bytes
 * itself): clear them and return. */
void Uart_IRQHandler(void)
{
    *(volatile uint32_t *)0x4000400Cu = 0xFu; /* UART0 INTCLEAR */
    *(volatile uint32_t *)0x4000500Cu = 0xFu; /* UART1 INTCLEAR */
}

void Default_Handler(void)
{
    for (;;) {
    }
}

void Reset_Handler(void)
{
    memcpy(&__data_start, &__data_load,
           (size_t)((uintptr_t)&__data_end - (uintptr_t)&__data_start));
    memset(&__bss_start, 0, (size_t)((uintptr_t)&__bss_end - (uintptr_t)&__bss_start));
#if defined(__ARM_FP)
    /* CP10/CP11 full access: the single-precision FPU of the M4F */
    *(volatile uint32_t *)0xE000ED88u |= 0xFu << 20;
    __asm volatile("dsb\n isb");
#endif
    main();
    for (;;) {
    }
}

__attribute__((section(".vectors"), used)) static void (*const vectors[20])(void) = {
    (void (*)(void))(uintptr_t)&__stack_top,
    Reset_Handler,
    Default_Handler, /* NMI */
    Default_Handler, /* HardFault */
    Default_Handler, /* MemManage */
    Default_Handler, /* BusFault */
    Default_Handler, /* UsageFault */
    0, 0, 0, 0,
    Default_Handler, /* SVC */
    Default_Handler, /* DebugMon */
    0,
    Default_Handler, /* PendSV */
    SysTick_Handler,
    Uart_IRQHandler, /* IRQ 0: UART0 RX (QEMU mps2: RX irq 0, 2; TX one above) */
    Uart_IRQHandler, /* IRQ 1: UART0 TX */
    Uart_IRQHandler, /* IRQ 2: UART1 RX */
    Uart_IRQHandler, /* IRQ 3: UART1 TX */
};
