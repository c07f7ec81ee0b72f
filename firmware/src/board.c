/* The board (imucal/board.h): init, boot, resets and the serial link;
 * the DIDs, memory services, stream and field updates are in board_*.c. */
#include "fp_contract_off.h"
#include "board_priv.h"

#include <string.h>

#include "imucal/crc.h"
#include "imucal/fmath.h"
#include "imucal/selftest.h"
#include "imucal/status.h"

/* -- identity ------------------------------------------------------------- */

static void build_identity(imucal_board_t *b)
{
    const imucal_board_config_t *c = b->cfg;
    uint8_t *p = b->identity;
    memset(p, 0, IMUCAL_IDENTITY_LEN);
    memcpy(p, c->uid, 12);
    memcpy(p + 12, c->serial, 16);
    imucal_put_u16(p + 28, c->hw_version);
    p[30] = c->fw_version[0];
    p[31] = c->fw_version[1];
    p[32] = c->fw_version[2];
    imucal_put_u16(p + 34, IMUCAL_PROTOCOL_VERSION);
    imucal_put_u16(p + 36, IMUCAL_LAYOUT_VERSION);
    imucal_put_u16(p + 38, c->node_id);
    imucal_put_f32(p + 40, (float)c->gyro_lsb);
    imucal_put_f32(p + 44, (float)c->accel_lsb);
    imucal_put_f32(p + 48, (float)c->temp_lsb);
    /* as configured, unless the link cannot carry it (link_bits_per_s) */
    imucal_put_u16(p + 52, c->link_bits_per_s ? b->max_rate : c->max_rate);
    imucal_put_u16(p + 54, c->product_id);
    memcpy(p + 56, c->model, 16);
}

/* -- NVM helpers ---------------------------------------------------------- */

/* Read and check one slot into imucal_bd_scratch; returns validity, *seq when valid. */
static int slot_check(imucal_board_t *b, unsigned slot, uint32_t *seq)
{
    uint8_t *buf = imucal_bd_scratch(b);
    *seq = 0;
    if (imucal_nvm_read_slot(&b->flash, slot, buf) != IMUCAL_OK)
        return 0;
    if (imucal_nvm_check(buf, IMUCAL_RECORD_SIZE, b->cfg->uid) != IMUCAL_NVM_VALID)
        return 0;
    *seq = imucal_nvm_stored_sequence(buf);
    return 1;
}

/* §7.4 on the slots as they are in flash now. */
uint8_t imucal_bd_newest_slot(imucal_board_t *b, int valid[2], uint32_t seq[2])
{
    valid[0] = slot_check(b, 0, &seq[0]);
    valid[1] = slot_check(b, 1, &seq[1]);
    return imucal_nvm_select(valid[0], seq[0], valid[1], seq[1]);
}

void imucal_bd_est_config(const imucal_nvm_header_t *h, imucal_est_config_t *cfg)
{
    cfg->breakpoint = (double)h->breakpoint;
    cfg->t_ref = (double)h->t_ref;
    cfg->min_dt = (double)h->min_dt;
    cfg->n_cap = (double)h->n_cap;
    cfg->decay = (double)h->decay;
    cfg->min_spread = (double)h->min_spread;
    cfg->centred = (uint8_t)(h->flags & 1u);
}

/* The calibration of one stored sensor, as the reference's _fit_of: a
 * record whose parameters the estimator refuses runs that sensor raw.
 * state is the caller's scratch for the decoded sums. */
static int load_fit(const uint8_t *rec, const imucal_nvm_header_t *h, unsigned sensor,
                    double state[IMUCAL_STATE_LEN], imucal_fit_t *fit)
{
    imucal_est_config_t cfg;
    imucal_bd_est_config(h, &cfg);
    if (imucal_est_config_check(&cfg) != IMUCAL_OK)
        return 0;
    imucal_nvm_state(rec, sensor, state);
    if (imucal_est_state_check(state) != IMUCAL_OK)
        return 0;
    return imucal_est_fit(&cfg, state, (imucal_model_t)h->model, fit) == IMUCAL_OK;
}

/* Run the (valid) record rec of slot: its calibration compensates from now. */
void imucal_bd_run_record(imucal_board_t *b, uint8_t slot, const uint8_t *rec)
{
    imucal_nvm_header_t h;
    unsigned s;
    imucal_nvm_header(rec, &h);
    for (s = 0; s < 2u; s++)
        b->comp.fit_ok[s] = (uint8_t)load_fit(rec, &h, s, b->fit_state, &b->comp.fit[s]);
    b->comp.t_min = (double)h.t_min;
    b->comp.t_max = (double)h.t_max;
    b->has_comp = b->numerics_ok; /* a build that fails the self-test never compensates */
    b->active_slot = slot;
    b->active_seq = imucal_nvm_stored_sequence(rec);
}

static void boot(imucal_board_t *b, uint64_t now_us, uint64_t sample_us, uint32_t busy_us)
{
    int valid[2];
    uint32_t seq[2];
    b->counters.boots++;
    imucal_retained_validate(b->retained, IMUCAL_RATE_DEFAULT < b->max_rate
                                              ? (uint16_t)IMUCAL_RATE_DEFAULT : b->max_rate);
    b->staged = 0;
    b->push_head = b->push_len = 0; /* the IMU pipeline restarts with the MCU */
    memset(b->buffer, 0xFF, sizeof b->buffer);
    memset(b->residual, 0, sizeof b->residual);
    b->streamed = 0;
    b->active_seq = 0;
    b->reset_pending = IMUCAL_BD_RESET_NONE;
    imucal_uds_boot(&b->uds, &b->uds_cfg, b->retained, now_us, busy_us);
    b->streaming = 0;
    b->overrun = 0;
    b->seq = 0;
    b->sent = 0;
    b->run_rate = b->retained->stream_rate;
    b->run_k = 0;
    b->run_t0_us = sample_us;
    b->boot_sample_us = sample_us;
    b->sample_now_us = sample_us;
    b->has_comp = 0;
    b->active_slot = imucal_bd_newest_slot(b, valid, seq);
    if (b->active_slot != IMUCAL_NO_SLOT) {
        /* Read again (imucal_bd_scratch holds the last slot checked) and check again:
         * a read that fails now leaves the board uncalibrated, not running
         * whatever the buffer held. */
        uint8_t *rec = imucal_bd_scratch(b);
        if (imucal_nvm_read_slot(&b->flash, b->active_slot, rec) == IMUCAL_OK &&
            imucal_nvm_check(rec, IMUCAL_RECORD_SIZE, b->cfg->uid) == IMUCAL_NVM_VALID) {
            imucal_bd_run_record(b, b->active_slot, rec);
            imucal_bd_field_boot(b, rec);
            return;
        }
        b->active_slot = IMUCAL_NO_SLOT;
    }
    imucal_bd_field_boot(b, NULL);
}

/* Reset now, unless the port resets itself once its link has flushed
 * (cfg->port_resets: imucal_board_reset_due / imucal_board_reset). */
static void reset_now(imucal_board_t *b, uint64_t now_us)
{
    int kind = b->reset_pending;
    b->reset_pending = IMUCAL_BD_RESET_NONE;
    if (kind == IMUCAL_BD_RESET_NONE)
        return;
    /* On an MCU this does not return; a host port reboots in place. */
    b->hal->reset(b->hal->ctx,
                  kind == IMUCAL_BD_RESET_POWER ? IMUCAL_RESET_POWER_LOST : IMUCAL_RESET_REQUESTED);
    boot(b, now_us, b->sample_now_us,
         kind == IMUCAL_BD_RESET_POWER ? b->cfg->power_off_us : b->cfg->boot_busy_us);
}

void imucal_bd_do_reset(imucal_board_t *b, uint64_t now_us)
{
    /* A power loss is not the port's to defer: the emulated MCU is dark. */
    if (b->cfg->port_resets && b->reset_pending == IMUCAL_BD_RESET_REQUESTED)
        return;
    reset_now(b, now_us);
}

/* -- links ---------------------------------------------------------------- */

static void uart_put(void *ctx, const uint8_t *data, size_t len)
{
    const imucal_hal_t *hal = (const imucal_hal_t *)ctx;
    if (len)
        hal->uart_tx(hal->ctx, data, len);
}

/* v1.1 (§1): a UDS message or LINK_NAK is followed by a second 0x00, so a
 * damaged delimiter still ends its frame; samples are not. */
void imucal_bd_send_payload(imucal_board_t *b, uint8_t type, const uint8_t *data, size_t len,
                         uint8_t *frame_start)
{
    static const uint8_t delimiter = 0x00;
    /* The type byte goes just before the data when there is room (the
     * response buffer keeps byte 0 for it), else through a small copy. */
    if (frame_start != NULL && frame_start + 1 == data) {
        frame_start[0] = type;
        imucal_frame_write(frame_start, len + 1u, uart_put, (void *)b->hal);
    } else {
        uint8_t tmp[1u + IMUCAL_SAMPLE_LEN];
        if (len > IMUCAL_SAMPLE_LEN)
            return; /* only small messages take this path */
        tmp[0] = type;
        memcpy(tmp + 1, data, len);
        imucal_frame_write(tmp, len + 1u, uart_put, (void *)b->hal);
    }
    if (type != IMUCAL_PT_SAMPLE)
        uart_put((void *)b->hal, &delimiter, 1);
}

static void send_nak(imucal_board_t *b, uint8_t reason)
{
    b->counters.naks++;
    imucal_bd_send_payload(b, IMUCAL_PT_LINK_NAK, &reason, 1, NULL);
}

static void uds_send(void *app, const uint8_t *resp, size_t len)
{
    imucal_board_t *b = (imucal_board_t *)app;
    if (b->cfg->uds_out) {
        b->cfg->uds_out(b->cfg->link_ctx, resp, len);
        return;
    }
    imucal_bd_send_payload(b, IMUCAL_PT_UDS, resp, len, resp == b->tx + 1 ? b->tx : NULL);
}

static void uds_relocked(void *app)
{
    imucal_board_t *b = (imucal_board_t *)app;
    b->staged = 0; /* its authorisation is gone, and so is the staging buffer's (§5.10) */
    memset(b->buffer, 0xFF, sizeof b->buffer);
}

static void uds_reset_requested(void *app)
{
    ((imucal_board_t *)app)->reset_pending = IMUCAL_BD_RESET_REQUESTED;
}

/* -- public --------------------------------------------------------------- */

int imucal_board_init(imucal_board_t *b, const imucal_board_config_t *cfg,
                      const imucal_hal_t *hal, const imucal_nvm_layout_t *layout,
                      imucal_retained_t *retained, uint64_t now_us, uint64_t sample_us)
{
    if (b == NULL || cfg == NULL || hal == NULL || layout == NULL || retained == NULL)
        return IMUCAL_EINVAL;
    if (cfg->secret == NULL || cfg->secret_len < IMUCAL_MIN_SECRET_LEN)
        return IMUCAL_EINVAL;
    if (imucal_nvm_layout_check(layout) != IMUCAL_OK)
        return IMUCAL_EINVAL;
    memset(b, 0, sizeof *b);
    b->cfg = cfg;
    b->hal = hal;
    b->flash.hal = hal;
    b->flash.layout = layout;
    b->retained = retained;
    b->max_rate = cfg->max_rate < IMUCAL_RATE_MIN   ? (uint16_t)IMUCAL_RATE_MIN
                  : cfg->max_rate > IMUCAL_RATE_MAX ? (uint16_t)IMUCAL_RATE_MAX
                                                    : cfg->max_rate;
    if (cfg->link_bits_per_s) {
        /* the stream may take 80 % of the link; the rest is for services */
        uint32_t bits = cfg->sample_bits ? cfg->sample_bits : IMUCAL_UART_SAMPLE_BITS;
        uint32_t cap = (uint32_t)((uint64_t)cfg->link_bits_per_s * 8u / 10u / bits);
        if (cap < IMUCAL_RATE_MIN)
            cap = IMUCAL_RATE_MIN;
        if (cap < b->max_rate)
            b->max_rate = (uint16_t)cap;
    }
    if (cfg->field_policy)
        b->policy = *cfg->field_policy;
    else
        imucal_field_policy_default(&b->policy);
    build_identity(b);
    b->numerics_ok = imucal_numerics_selftest() == IMUCAL_OK;
    imucal_rx_init(&b->rx);
    imucal_bd_dids_install(&b->uds_cfg);
    imucal_bd_routines_install(&b->uds_cfg); /* and the memory services */
    b->uds_cfg.secret = cfg->secret;
    b->uds_cfg.secret_len = cfg->secret_len;
    b->uds_cfg.uid = cfg->uid;
    b->uds_cfg.hal = hal;
    b->uds_cfg.app = b;
    b->uds_cfg.send = uds_send;
    b->uds_cfg.relocked = uds_relocked;
    b->uds_cfg.reset_requested = uds_reset_requested;
    b->uds_cfg.resp_buf = b->tx + 1;
    b->uds_cfg.resp_cap = IMUCAL_UDS_MAX;
    boot(b, now_us, sample_us, 0);
    return IMUCAL_OK;
}

void imucal_board_power_cycle(imucal_board_t *b, uint64_t now_us, uint64_t sample_us)
{
    b->retained->magic = 0; /* RAM does not survive a power cycle */
    if (sample_us > b->sample_now_us)
        b->sample_now_us = sample_us;
    boot(b, now_us, b->sample_now_us, 0);
}

void imucal_board_request(imucal_board_t *b, const uint8_t *req, size_t len, uint64_t now_us,
                          uint64_t sample_us)
{
    imucal_bd_advance(b, sample_us);
    b->counters.uds++;
    if (len > 0) { /* a host is attached for S3 after any request (§8.7 rule 3) */
        b->host_seen = 1;
        b->host_seen_us = now_us;
    }
    imucal_uds_handle(&b->uds, req, len, now_us);
    imucal_bd_do_reset(b, now_us);
}

void imucal_board_rx(imucal_board_t *b, const uint8_t *data, size_t len, uint64_t now_us,
                     uint64_t sample_us)
{
    size_t i;
    imucal_bd_advance(b, sample_us);
    for (i = 0; i < len; i++) {
        size_t n;
        const uint8_t *p;
        /* v1.1 §1 rule 7: every frame dropped by rules 2 - 5 gets a LINK_NAK. */
        switch (imucal_rx_byte(&b->rx, data[i])) {
        case IMUCAL_RX_FRAME:
            break;
        case IMUCAL_RX_OVERSIZE:
            send_nak(b, IMUCAL_NAK_OVERSIZE);
            continue;
        case IMUCAL_RX_COBS:
            send_nak(b, IMUCAL_NAK_COBS);
            continue;
        case IMUCAL_RX_SHORT:
            send_nak(b, IMUCAL_NAK_SHORT);
            continue;
        case IMUCAL_RX_CRC:
            send_nak(b, IMUCAL_NAK_CRC);
            continue;
        default:
            continue;
        }
        p = imucal_rx_payload(&b->rx, &n);
        switch (imucal_payload_classify(p, n)) {
        case IMUCAL_PAYLOAD_UDS:
            imucal_board_request(b, p + 1, n - 1u, now_us, sample_us);
            break;
        case IMUCAL_PAYLOAD_SAMPLE:
        case IMUCAL_PAYLOAD_LINK_NAK:
            b->counters.host_samples++; /* well-formed, but not for a board: ignored */
            break;
        case IMUCAL_PAYLOAD_UNKNOWN_TYPE:
            b->counters.unknown_type++;
            send_nak(b, IMUCAL_NAK_PAYLOAD);
            break;
        default:
            b->counters.bad_length++;
            send_nak(b, IMUCAL_NAK_PAYLOAD);
            break;
        }
    }
}

int imucal_board_reset_due(const imucal_board_t *b)
{
    return b->reset_pending != IMUCAL_BD_RESET_NONE;
}

void imucal_board_reset(imucal_board_t *b, uint64_t now_us)
{
    reset_now(b, now_us);
}
