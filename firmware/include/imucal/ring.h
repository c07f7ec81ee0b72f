/* A lock-free single-producer / single-consumer byte ring, for the bytes a
 * UART (or CAN) receive ISR hands to the main loop, which then calls
 * imucal_uart_link_rx: the core never runs in an ISR (README, porting checklist).
 *
 * The producer (the ISR) only writes head, the consumer (the main loop) only
 * writes tail; each reads the other's index once per call. On a single-core
 * Cortex-M a compiler barrier orders the data before the index; a port with
 * a second core or a DMA master defines IMUCAL_RING_BARRIER() as __DMB().
 * Caller-owned storage, size a power of two (2 .. 2^31); a full ring drops
 * the new byte and counts it (the framing then NAKs the damaged frame).
 */
#ifndef IMUCAL_RING_H
#define IMUCAL_RING_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#ifndef IMUCAL_RING_BARRIER
#if defined(__GNUC__)
#define IMUCAL_RING_BARRIER() __asm__ volatile("" ::: "memory")
#else
#define IMUCAL_RING_BARRIER() ((void)0)
#endif
#endif

typedef struct {
    uint8_t *buf;
    uint32_t mask;
    volatile uint32_t head;    /* written by the producer only */
    volatile uint32_t tail;    /* written by the consumer only */
    volatile uint32_t dropped; /* written by the producer only */
} imucal_ring_t;

/* IMUCAL_OK, or IMUCAL_EINVAL when size is not a power of two >= 2. */
int imucal_ring_init(imucal_ring_t *r, uint8_t *buf, uint32_t size);
/* Producer: store one byte; 0, or IMUCAL_ENOSPC (dropped, counted) when full. */
int imucal_ring_put(imucal_ring_t *r, uint8_t byte);
/* Consumer: move up to cap bytes out; returns how many. */
size_t imucal_ring_get(imucal_ring_t *r, uint8_t *out, size_t cap);
/* Bytes waiting (either side; a snapshot). */
uint32_t imucal_ring_count(const imucal_ring_t *r);

#ifdef __cplusplus
}
#endif

#endif
