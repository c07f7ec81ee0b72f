/* ISO 15765-2 (ISO-TP) server for one node, SPEC §4: normal 11-bit
 * addressing, classic frames of 8 bytes padded with 0xCC, the board's flow
 * control BS 0 / STmin 0, messages up to 4095 bytes (bounded by the
 * caller's buffers). Pure: frames in (imucal_isotp_rx), frames out through
 * can_tx, timers from the caller's clock (imucal_isotp_poll).
 *
 * One message in each direction at a time (UDS is request/response):
 *  - receive: SF delivers at once; FF answers FC CTS (or FC OVFLW when the
 *    message exceeds rx_cap) and collects CFs in order; a wrong sequence
 *    number or N_Cr (1 s without a CF) drops the message.
 *  - send: up to 7 bytes as a SF; longer as FF, then CFs after the host's
 *    FC CTS (its BS and STmin honoured), FC WAIT re-arms N_Bs, FC OVFLW or
 *    N_Bs (1 s without FC) abandons the message. imucal_isotp_send copies
 *    the message into tx_buf, so the caller's buffer is free on return.
 *  - can_tx returns 0, or IMUCAL_EAGAIN when the controller's mailboxes are
 *    full: the frame is offered again at the next imucal_isotp_poll.
 */
#ifndef IMUCAL_ISOTP_H
#define IMUCAL_ISOTP_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define IMUCAL_ISOTP_PAD 0xCCu
#define IMUCAL_ISOTP_N_BS_US 1000000u
#define IMUCAL_ISOTP_N_CR_US 1000000u

typedef int (*imucal_can_tx_fn)(void *ctx, uint32_t id, const uint8_t data[8]);
typedef void (*imucal_isotp_deliver_fn)(void *ctx, const uint8_t *msg, size_t len);

typedef struct {
    uint32_t rx_id, tx_id;         /* 0x600 + n, 0x680 + n */
    uint8_t *rx_buf;               /* caller-owned, rx_cap bytes */
    size_t rx_cap;
    uint8_t *tx_buf;               /* caller-owned, tx_cap bytes */
    size_t tx_cap;
    imucal_can_tx_fn can_tx;       /* called with tx_ctx */
    void *tx_ctx;
    imucal_isotp_deliver_fn deliver; /* called with ctx */
    void *ctx;
} imucal_isotp_config_t;

typedef struct {
    uint32_t sf_in, ff_in, cf_in, fc_in, bad_in;  /* frames taken, by type */
    uint32_t rx_aborted, tx_aborted, overflow;     /* messages lost */
    uint32_t frames_out, tx_busy, tx_lost;         /* sent; refused; lost (two refused) */
} imucal_isotp_stats_t;

typedef struct {
    const imucal_isotp_config_t *cfg;
    imucal_isotp_stats_t stats;
    /* receive */
    uint8_t rx_active, rx_sn;
    size_t rx_len, rx_got;
    uint64_t rx_deadline_us;
    /* send */
    uint8_t tx_state;   /* idle, frame pending, waiting FC, sending CFs */
    uint8_t tx_sn, tx_bs, tx_block_left;
    uint32_t tx_stmin_us;
    size_t tx_len, tx_off;
    uint64_t tx_deadline_us, tx_next_us;
    uint8_t pending[8]; /* a frame can_tx refused */
    uint8_t pending_ok;
} imucal_isotp_t;

void imucal_isotp_init(imucal_isotp_t *s, const imucal_isotp_config_t *cfg);
/* A frame received on cfg->rx_id (dlc bytes of data). */
void imucal_isotp_rx(imucal_isotp_t *s, const uint8_t *data, size_t dlc, uint64_t now_us);
/* Start sending a message: IMUCAL_OK, IMUCAL_EAGAIN (a message is still
 * going out), IMUCAL_ENOSPC (longer than tx_cap or 4095), IMUCAL_EINVAL (0). */
int imucal_isotp_send(imucal_isotp_t *s, const uint8_t *msg, size_t len, uint64_t now_us);
/* Timers, STmin pacing, frames can_tx refused. */
void imucal_isotp_poll(imucal_isotp_t *s, uint64_t now_us);
/* 1 while a message is being sent. */
int imucal_isotp_busy(const imucal_isotp_t *s);
/* Abandon both directions (the controller went bus-off): a message being
 * sent or received and a frame waiting for a mailbox, each counted in
 * tx_aborted / rx_aborted / tx_lost. Returns how many messages were lost. */
uint32_t imucal_isotp_abort(imucal_isotp_t *s);

#ifdef __cplusplus
}
#endif

#endif
