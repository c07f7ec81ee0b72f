/* The board's UART link, SPEC §1 - §2: the framing receiver, LINK_NAKs, and
 * a transmit queue whose bytes a DMA transfer can own.
 *
 * Receive: the port hands the station's bytes to imucal_uart_link_rx (from
 * the main loop; an RX ISR puts them into an imucal_ring_t first, ring.h).
 * Good UDS payloads go to imucal_board_request; a frame dropped by §1 rules
 * 2 - 5 gets a LINK_NAK (rule 7); SAMPLE and LINK_NAK payloads from the host
 * are ignored.
 *
 * Transmit: every frame (UDS answers, samples, LINK_NAKs) is encoded into
 * the caller's queue buf (a ring of cap bytes), and the link hands the
 * queued bytes to the port in contiguous runs:
 *
 *     tx(ctx, data, len)   start sending len bytes at data. The port owns
 *                          them until it calls imucal_uart_link_tx_done: they
 *                          stay valid and unchanged, and the link calls tx
 *                          again only after that (one transfer at a time).
 *                          A DMA port starts the transfer and returns; a
 *                          polled port writes the bytes and calls tx_done
 *                          before it returns.
 *
 * imucal_uart_link_tx_done may run in an ISR (the DMA's transfer-complete
 * interrupt): it only releases the bytes. The next run is started by the
 * main loop, at the next frame queued or at imucal_uart_link_poll (which a
 * DMA port calls in its main loop; the completion interrupt wakes a WFI).
 *
 * No frame overwrites bytes a transfer still owns: a frame that does not fit
 * in the free part of the queue is refused and counted. UDS answers may use
 * the whole queue; samples and LINK_NAKs must leave IMUCAL_UART_LINK_RESERVE
 * bytes free (the longest answer and one responsePending), less the bytes
 * the last answer still holds in the queue (the host asks again only once it
 * has that answer, whose bytes are then free), so a stream never crowds out
 * an answer. A refused sample is dropped and the next one carries OVERRUN
 * (§5.6).
 */
#ifndef IMUCAL_UART_LINK_H
#define IMUCAL_UART_LINK_H

#include <stddef.h>
#include <stdint.h>

#include "imucal/board.h"
#include "imucal/framing.h"

#ifdef __cplusplus
extern "C" {
#endif

/* The longest UDS answer on the wire (a 1,024-byte payload, v1.1's second
 * delimiter) and one responsePending (7F sid 78: 9 bytes). */
#define IMUCAL_UART_LINK_RESERVE (IMUCAL_MAX_FRAME + 1u + 9u)
/* One sample on the wire (IMUCAL_UART_SAMPLE_BITS / 10). */
#define IMUCAL_UART_SAMPLE_FRAME 26u
/* The smallest queue: the reserve, one sample, and the byte that tells a
 * full ring from an empty one; a polled port needs no more. A DMA port gives
 * more: samples may take cap - 1,043 bytes, in flight answer or not (2 KiB:
 * 38 samples, what 115,200 baud brings during the longest answer;
 * firmware/README.md). */
#define IMUCAL_UART_LINK_MIN_BUF (IMUCAL_UART_LINK_RESERVE + IMUCAL_UART_SAMPLE_FRAME + 1u)

typedef void (*imucal_uart_tx_fn)(void *ctx, const uint8_t *data, size_t len);

typedef struct {
    uint32_t host_samples;    /* SAMPLE / LINK_NAK payloads from the host: ignored */
    uint32_t unknown_type;
    uint32_t bad_length;
    uint32_t naks;            /* LINK_NAKs queued (§1 rule 7) */
    uint32_t naks_refused;    /* LINK_NAKs the queue had no room for */
    uint32_t uds_refused;     /* UDS answers the queue had no room for */
    uint32_t samples_refused; /* samples the queue had no room for (OVERRUN) */
    uint32_t transfers;       /* tx calls */
} imucal_uart_link_stats_t;

typedef struct {
    imucal_rx_t rx;
    imucal_uart_link_stats_t stats;
    imucal_board_t *board;
    imucal_uart_tx_fn tx;
    void *ctx;
    uint8_t *buf;
    uint32_t cap;
    uint32_t head;               /* main loop: where the next frame goes */
    uint32_t write;              /* main loop: the frame being encoded */
    uint32_t uds_end, uds_len;   /* main loop: the last answer's end and length */
    volatile uint32_t tail;      /* the first byte not yet done (tx_done) */
    volatile uint32_t in_flight; /* bytes the port owns (tx, not yet tx_done); 0: idle */
} imucal_uart_link_t;

/* Set up the link on the caller's queue (cap >= IMUCAL_UART_LINK_MIN_BUF)
 * and make it cfg's link (before imucal_board_init, which keeps cfg).
 * IMUCAL_EINVAL for a short queue or no tx. */
int imucal_uart_link_init(imucal_uart_link_t *l, imucal_board_config_t *cfg, uint8_t *buf,
                          size_t cap, imucal_uart_tx_fn tx, void *ctx);
/* The board the link serves (after imucal_board_init). */
void imucal_uart_link_bind(imucal_uart_link_t *l, imucal_board_t *b);
/* Bytes from the station; complete requests are answered at once. Main loop. */
void imucal_uart_link_rx(imucal_uart_link_t *l, const uint8_t *data, size_t len,
                         uint64_t now_us, uint64_t sample_us);
/* The transfer tx started has completed: its bytes are free. ISR-safe. */
void imucal_uart_link_tx_done(imucal_uart_link_t *l);
/* Start the next transfer if one is queued and none is in flight. Main loop. */
void imucal_uart_link_poll(imucal_uart_link_t *l);
/* 1 while queued bytes have not all completed (tx_done). */
int imucal_uart_link_busy(const imucal_uart_link_t *l);

#ifdef __cplusplus
}
#endif

#endif
