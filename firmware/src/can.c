#include "imucal/can.h"

#include <string.h>

#include "imucal/status.h"

void imucal_can_sample_frames(const uint8_t s[IMUCAL_SAMPLE_LEN], uint8_t out[3][8])
{
    /* §3: seq u16 @0, t_us u32 @2, temp i16 @6, gyro @8, accel @14, status @20 */
    out[0][0] = out[1][0] = out[2][0] = s[0];
    out[0][1] = s[20];
    memcpy(out[0] + 2, s + 6, 2);
    memcpy(out[0] + 4, s + 2, 4);
    out[1][1] = out[2][1] = 0;
    memcpy(out[1] + 2, s + 8, 6);
    memcpy(out[2] + 2, s + 14, 6);
}

/* The state the port reported, acted on (main loop: poll and frames). A
 * bus-off the controller left again before the link looked (bxCAN ABOM = 1
 * recovers in 128 x 11 bit times) still counts and abandons the transfers:
 * the ISR counts every report of one. */
static void track_state(imucal_can_link_t *l, uint64_t now)
{
    uint32_t n = l->bus_off_reports;
    uint8_t st = l->reported;
    if (n != l->bus_off_seen) {
        l->bus_off_seen = n;
        l->stats.bus_off++;
        l->stats.transfers_lost += imucal_isotp_abort(&l->tp);
        l->bus_off_us = now;
        l->recover_asked = 0;
        l->state = IMUCAL_CAN_BUS_OFF;
    }
    if (st == l->state)
        return;
    if (l->state == IMUCAL_CAN_BUS_OFF)
        l->stats.recoveries++;
    if (st == IMUCAL_CAN_ERROR_PASSIVE)
        l->stats.error_passive++;
    l->state = st;
}

static int bus_off(const imucal_can_link_t *l)
{
    return l->state == IMUCAL_CAN_BUS_OFF;
}

static int link_uds(void *ctx, const uint8_t *resp, size_t len)
{
    imucal_can_link_t *l = (imucal_can_link_t *)ctx;
    if (bus_off(l)) {
        l->stats.uds_bus_off++;
        return IMUCAL_EAGAIN;
    }
    return imucal_isotp_send(&l->tp, resp, len, l->now_us);
}

static int link_sample(void *ctx, const uint8_t sample[IMUCAL_SAMPLE_LEN])
{
    imucal_can_link_t *l = (imucal_can_link_t *)ctx;
    static const uint32_t base[3] = {IMUCAL_CAN_SAMPLE_A, IMUCAL_CAN_SAMPLE_G,
                                     IMUCAL_CAN_SAMPLE_X};
    uint8_t f[3][8];
    unsigned i;
    if (bus_off(l)) {
        l->stats.samples_bus_off++;
        return IMUCAL_EAGAIN;
    }
    imucal_can_sample_frames(sample, f);
    for (i = 0; i < 3u; i++)
        if (l->can_tx(l->ctx, base[i] + l->node_id, f[i]) != IMUCAL_OK) {
            l->stats.samples_refused++;
            return IMUCAL_EAGAIN; /* the rest of it is lost too: the host drops it */
        }
    return IMUCAL_OK;
}

static int link_busy(void *ctx)
{
    return imucal_can_link_busy((const imucal_can_link_t *)ctx);
}

static const imucal_link_t link_ops = {link_uds, link_sample, link_busy, NULL};

static void deliver(void *ctx, const uint8_t *msg, size_t len)
{
    imucal_can_link_t *l = (imucal_can_link_t *)ctx;
    if (l->board)
        imucal_board_request(l->board, msg, len, l->now_us, l->sample_us);
}

int imucal_can_link_init(imucal_can_link_t *l, imucal_board_config_t *cfg, uint16_t node_id,
                         imucal_can_tx_fn can_tx, void *ctx)
{
    if (node_id < 1u || node_id > 63u || can_tx == NULL)
        return IMUCAL_EINVAL;
    memset(l, 0, sizeof *l);
    l->node_id = node_id;
    l->can_tx = can_tx;
    l->ctx = ctx;
    l->holdoff_us = IMUCAL_CAN_RECOVER_HOLDOFF_US;
    l->tp_cfg.rx_id = IMUCAL_CAN_REQUEST + node_id;
    l->tp_cfg.tx_id = IMUCAL_CAN_RESPONSE + node_id;
    l->tp_cfg.rx_buf = l->rx;
    l->tp_cfg.rx_cap = sizeof l->rx;
    l->tp_cfg.tx_buf = l->tx;
    l->tp_cfg.tx_cap = sizeof l->tx;
    l->tp_cfg.can_tx = can_tx;
    l->tp_cfg.tx_ctx = ctx;
    l->tp_cfg.deliver = deliver;
    l->tp_cfg.ctx = l;
    imucal_isotp_init(&l->tp, &l->tp_cfg);
    cfg->link = link_ops;
    cfg->link.ctx = l;
    cfg->sample_bits = IMUCAL_CAN_SAMPLE_BITS;
    return IMUCAL_OK;
}

void imucal_can_link_bind(imucal_can_link_t *l, imucal_board_t *b)
{
    l->board = b;
}

void imucal_can_link_set_recover(imucal_can_link_t *l, imucal_can_recover_fn recover,
                                 uint32_t holdoff_us)
{
    l->recover = recover;
    l->holdoff_us = holdoff_us;
}

void imucal_can_link_error_state(imucal_can_link_t *l, imucal_can_state_t state)
{
    if (state == IMUCAL_CAN_BUS_OFF)
        l->bus_off_reports++; /* the only writer: the port's ISR (or its loop) */
    l->reported = (uint8_t)state;
}

int imucal_can_link_busy(const imucal_can_link_t *l)
{
    return imucal_isotp_busy(&l->tp);
}

void imucal_can_link_rx(imucal_can_link_t *l, uint32_t id, const uint8_t *data, size_t dlc,
                        uint64_t now_us, uint64_t sample_us)
{
    if (id != l->tp_cfg.rx_id)
        return;
    track_state(l, now_us);
    if (bus_off(l)) {
        l->stats.frames_bus_off++; /* a bus-off controller takes nothing from the bus */
        return;
    }
    l->now_us = now_us;
    l->sample_us = sample_us;
    imucal_isotp_rx(&l->tp, data, dlc, now_us);
}

void imucal_can_link_poll(imucal_can_link_t *l, uint64_t now_us)
{
    l->now_us = now_us;
    track_state(l, now_us);
    if (bus_off(l)) {
        if (!l->recover_asked && l->recover && now_us - l->bus_off_us >= l->holdoff_us) {
            l->recover_asked = 1;
            l->stats.recover_calls++;
            l->recover(l->ctx);
        }
        return;
    }
    imucal_isotp_poll(&l->tp, now_us);
}
