#include "imucal/isotp.h"

#include <string.h>

#include "imucal/status.h"

#define MAX_MSG 4095u
enum { TX_IDLE = 0, TX_WAIT_FC, TX_CF };

static void frame(uint8_t out[8], const uint8_t *head, size_t nh, const uint8_t *data, size_t nd)
{
    memset(out, IMUCAL_ISOTP_PAD, 8);
    memcpy(out, head, nh);
    if (nd)
        memcpy(out + nh, data, nd);
}

/* Offer a frame to the controller; keep it when refused. One frame waits at
 * most: when the one already waiting is still refused, this one is lost
 * (counted; the host's N_Cr / N_Bs timer then ends the exchange). */
static int put(imucal_isotp_t *s, const uint8_t f[8])
{
    const imucal_isotp_config_t *c = s->cfg;
    if (s->pending_ok) {
        if (c->can_tx(c->tx_ctx, c->tx_id, s->pending) != IMUCAL_OK) {
            s->stats.tx_busy++;
            s->stats.tx_lost++;
            return 0;
        }
        s->pending_ok = 0;
        s->stats.frames_out++;
    }
    if (c->can_tx(c->tx_ctx, c->tx_id, f) != IMUCAL_OK) {
        memcpy(s->pending, f, 8);
        s->pending_ok = 1;
        s->stats.tx_busy++;
        return 0;
    }
    s->stats.frames_out++;
    return 1;
}

static void send_fc(imucal_isotp_t *s, uint8_t flow)
{
    uint8_t head[3], f[8];
    head[0] = (uint8_t)(0x30u | flow);
    head[1] = 0; /* BS 0: the whole message */
    head[2] = 0; /* STmin 0 */
    frame(f, head, 3, NULL, 0);
    (void)put(s, f); /* a refused FC waits in pending like any frame */
}

void imucal_isotp_init(imucal_isotp_t *s, const imucal_isotp_config_t *cfg)
{
    memset(s, 0, sizeof *s);
    s->cfg = cfg;
}

int imucal_isotp_busy(const imucal_isotp_t *s)
{
    return s->tx_state != TX_IDLE || s->pending_ok;
}

uint32_t imucal_isotp_abort(imucal_isotp_t *s)
{
    uint32_t lost = 0;
    if (s->tx_state != TX_IDLE) {
        s->tx_state = TX_IDLE;
        s->stats.tx_aborted++;
        lost++;
    } else if (s->pending_ok && !s->rx_active) {
        lost++; /* a single frame or the last CF (not an FC) that never got a mailbox */
    }
    if (s->pending_ok) {
        s->pending_ok = 0;
        s->stats.tx_lost++;
    }
    if (s->rx_active) {
        s->rx_active = 0;
        s->stats.rx_aborted++;
        lost++;
    }
    return lost;
}

static void deliver(imucal_isotp_t *s, size_t len)
{
    s->rx_active = 0;
    s->cfg->deliver(s->cfg->ctx, s->cfg->rx_buf, len);
}

static void on_fc(imucal_isotp_t *s, const uint8_t *d, size_t dlc, uint64_t now)
{
    uint8_t fs = d[0] & 0x0Fu, st;
    if (s->tx_state != TX_WAIT_FC || dlc < 3u)
        return; /* not waiting: ignored, as ISO 15765-2 says */
    if (fs == 1u) { /* WAIT */
        s->tx_deadline_us = now + IMUCAL_ISOTP_N_BS_US;
        return;
    }
    if (fs != 0u) { /* OVFLW or reserved */
        s->tx_state = TX_IDLE;
        s->stats.tx_aborted++;
        return;
    }
    s->tx_bs = d[1];
    s->tx_block_left = d[1];
    st = d[2];
    s->tx_stmin_us = st <= 0x7Fu ? 1000u * st : (st >= 0xF1u && st <= 0xF9u) ? 100u * (st - 0xF0u)
                                                                              : 127000u;
    s->tx_state = TX_CF;
    s->tx_next_us = now;
}

void imucal_isotp_rx(imucal_isotp_t *s, const uint8_t *d, size_t dlc, uint64_t now)
{
    const imucal_isotp_config_t *c = s->cfg;
    size_t n;
    if (dlc < 1u) {
        s->stats.bad_in++;
        return;
    }
    switch (d[0] >> 4) {
    case 0: /* SF */
        n = d[0] & 0x0Fu;
        if (n == 0 || n > 7u || n + 1u > dlc || n > c->rx_cap) {
            s->stats.bad_in++;
            return;
        }
        s->stats.sf_in++;
        if (s->rx_active)
            s->stats.rx_aborted++; /* a new message replaces the one in progress */
        memcpy(c->rx_buf, d + 1, n);
        deliver(s, n);
        return;
    case 1: /* FF */
        if (dlc < 8u) {
            s->stats.bad_in++;
            return;
        }
        n = ((size_t)(d[0] & 0x0Fu) << 8) | d[1];
        if (n < 8u) {
            s->stats.bad_in++;
            return;
        }
        s->stats.ff_in++;
        if (s->rx_active)
            s->stats.rx_aborted++;
        s->rx_active = 0;
        if (n > c->rx_cap) {
            s->stats.overflow++;
            send_fc(s, 2u); /* OVFLW */
            return;
        }
        memcpy(c->rx_buf, d + 2, 6);
        s->rx_len = n;
        s->rx_got = 6;
        s->rx_sn = 1;
        s->rx_active = 1;
        s->rx_deadline_us = now + IMUCAL_ISOTP_N_CR_US;
        send_fc(s, 0u); /* CTS */
        return;
    case 2: /* CF */
        if (!s->rx_active) {
            s->stats.bad_in++; /* no message to continue: ignored */
            return;
        }
        if ((d[0] & 0x0Fu) != s->rx_sn) {
            s->rx_active = 0;
            s->stats.rx_aborted++;
            return;
        }
        s->stats.cf_in++;
        n = s->rx_len - s->rx_got;
        if (n > 7u)
            n = 7u;
        if (n + 1u > dlc) {
            s->rx_active = 0;
            s->stats.rx_aborted++;
            return;
        }
        memcpy(c->rx_buf + s->rx_got, d + 1, n);
        s->rx_got += n;
        s->rx_sn = (uint8_t)((s->rx_sn + 1u) & 0x0Fu);
        s->rx_deadline_us = now + IMUCAL_ISOTP_N_CR_US;
        if (s->rx_got == s->rx_len)
            deliver(s, s->rx_len);
        return;
    case 3:
        s->stats.fc_in++;
        on_fc(s, d, dlc, now);
        imucal_isotp_poll(s, now);
        return;
    default:
        s->stats.bad_in++;
        return;
    }
}

int imucal_isotp_send(imucal_isotp_t *s, const uint8_t *msg, size_t len, uint64_t now)
{
    const imucal_isotp_config_t *c = s->cfg;
    uint8_t head[2], f[8];
    if (len == 0)
        return IMUCAL_EINVAL;
    if (len > c->tx_cap || len > MAX_MSG)
        return IMUCAL_ENOSPC;
    if (imucal_isotp_busy(s))
        return IMUCAL_EAGAIN;
    if (len <= 7u) {
        head[0] = (uint8_t)len;
        frame(f, head, 1, msg, len);
        (void)put(s, f);
        return IMUCAL_OK;
    }
    memcpy(c->tx_buf, msg, len);
    s->tx_len = len;
    s->tx_off = 6;
    s->tx_sn = 1;
    head[0] = (uint8_t)(0x10u | (len >> 8));
    head[1] = (uint8_t)len;
    frame(f, head, 2, msg, 6);
    s->tx_state = TX_WAIT_FC;
    s->tx_deadline_us = now + IMUCAL_ISOTP_N_BS_US;
    (void)put(s, f);
    return IMUCAL_OK;
}

void imucal_isotp_poll(imucal_isotp_t *s, uint64_t now)
{
    const imucal_isotp_config_t *c = s->cfg;
    if (s->pending_ok) {
        if (c->can_tx(c->tx_ctx, c->tx_id, s->pending) != IMUCAL_OK)
            return;
        s->pending_ok = 0;
        s->stats.frames_out++;
    }
    if (s->rx_active && now > s->rx_deadline_us) {
        s->rx_active = 0; /* N_Cr */
        s->stats.rx_aborted++;
    }
    if (s->tx_state == TX_WAIT_FC && now > s->tx_deadline_us) {
        s->tx_state = TX_IDLE; /* N_Bs */
        s->stats.tx_aborted++;
    }
    while (s->tx_state == TX_CF && !s->pending_ok && now >= s->tx_next_us) {
        uint8_t head[1], f[8];
        size_t n = s->tx_len - s->tx_off;
        if (n > 7u)
            n = 7u;
        head[0] = (uint8_t)(0x20u | s->tx_sn);
        frame(f, head, 1, c->tx_buf + s->tx_off, n);
        s->tx_off += n;
        s->tx_sn = (uint8_t)((s->tx_sn + 1u) & 0x0Fu);
        (void)put(s, f); /* refused: it is pending and goes first next time */
        if (s->tx_off >= s->tx_len) {
            s->tx_state = TX_IDLE;
            break;
        }
        if (s->tx_bs && --s->tx_block_left == 0) {
            s->tx_state = TX_WAIT_FC;
            s->tx_deadline_us = now + IMUCAL_ISOTP_N_BS_US;
            break;
        }
        if (s->tx_stmin_us) {
            s->tx_next_us = now + s->tx_stmin_us;
            break;
        }
    }
}
