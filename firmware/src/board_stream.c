/* The board's sample stream (§5.6, §8.6): the STREAM routine, the sample
 * clock, compensation, the pushed readings and the poll. */
#include "fp_contract_off.h"
#include "board_priv.h"

#include <string.h>

#include "imucal/fmath.h"
#include "imucal/status.h"

#define DEFAULT_BACKLOG 2000u
#define FRAC_ONE 65536
#define FRAC_HALF 32768

static void start_stream(imucal_board_t *b, uint16_t rate)
{
    b->streaming = 1;
    b->streamed = 1;
    memset(b->residual, 0, sizeof b->residual);
    b->run_rate = rate;
    b->run_t0_us = b->sample_now_us;
    b->run_k = 0;
    b->sent = 0;
}

int imucal_bd_rt_stream(void *app, imucal_uds_t *s, uint8_t type, const uint8_t *req, size_t len,
                     uint64_t now, imucal_resp_t *r)
{
    imucal_board_t *b = (imucal_board_t *)app;
    (void)s;
    (void)now;
    if (type == IMUCAL_RC_START) {
        uint16_t rate = b->retained->stream_rate;
        if (len != 4 && len != 6)
            return IMUCAL_NRC_INCORRECT_LENGTH;
        if (len == 6) {
            rate = imucal_get_u16(req + 4); /* does not change the STREAM_RATE DID */
            if (rate < IMUCAL_RATE_MIN || rate > b->max_rate)
                return IMUCAL_NRC_REQUEST_OUT_OF_RANGE;
        }
        start_stream(b, rate);
        return 0;
    }
    if (len != 4)
        return IMUCAL_NRC_INCORRECT_LENGTH;
    if (type == IMUCAL_RC_STOP) {
        b->streaming = 0;
        return 0;
    }
    imucal_resp_u8(r, b->streaming);
    imucal_resp_u16le(r, b->run_rate);
    return imucal_resp_u32le(r, b->sent);
}

uint64_t imucal_board_sample_time(const imucal_board_t *b, uint64_t k)
{
    uint64_t rate = b->run_rate;
    /* t0 + k / rate seconds, to the nearest microsecond */
    return b->run_t0_us + (2u * k * 1000000u + rate) / (2u * rate);
}

uint32_t imucal_board_due(const imucal_board_t *b, uint64_t sample_us, uint64_t *first_us,
                          uint64_t *step_num_us)
{
    uint64_t due, d;
    if (!b->streaming || sample_us < b->run_t0_us)
        return 0;
    d = sample_us - b->run_t0_us;
    /* sample k is due once k / rate seconds have passed */
    due = d * b->run_rate / 1000000u + 1u;
    if (first_us)
        *first_us = imucal_board_sample_time(b, b->run_k);
    if (step_num_us)
        *step_num_us = b->run_rate;
    if (due <= b->run_k)
        return 0;
    due -= b->run_k;
    return due > 0xFFFFFFFFu ? 0xFFFFFFFFu : (uint32_t)due;
}

static void put_i16(uint8_t *p, int16_t v)
{
    imucal_put_u16(p, (uint16_t)v);
}

/* floor(v / 65536) without relying on >> of a negative value. */
static int64_t floor_frac(int64_t v)
{
    int64_t q = v / FRAC_ONE;
    return (v % FRAC_ONE < 0) ? q - 1 : q;
}

/* §8.6 v1.1 on one axis: subtract the correction (in LSBs, c / lsb) with
 * error feedback; returns the output, sets *sat when it clipped. */
int16_t imucal_compensate_axis(int16_t raw, double corr_lsb, int64_t *r, int *sat)
{
    double qd = imucal_rint(corr_lsb * (double)FRAC_ONE);
    int64_t q, v, out;
    if (raw == IMUCAL_INVALID_RAW || !imucal_isfinite(qd))
        return raw; /* a failed read passes through and keeps its residual */
    /* |q| beyond 2^62 means an absurd correction: clip it, the output
     * saturates either way (and int64 arithmetic stays defined). */
    if (qd > 4611686018427387904.0)
        qd = 4611686018427387904.0;
    if (qd < -4611686018427387904.0)
        qd = -4611686018427387904.0;
    q = (int64_t)qd;
    v = *r + (int64_t)raw * FRAC_ONE - q;
    out = floor_frac(v + FRAC_HALF);
    if (out > 32767 || out < -32767) {
        *r = 0;
        *sat = 1;
        return out > 0 ? 32767 : -32767;
    }
    *r = v - out * FRAC_ONE;
    return (int16_t)out;
}

void imucal_board_encode_sample(const imucal_board_t *b, const imucal_reading_t *r,
                                uint16_t seq, uint32_t t_us, uint8_t extra_status,
                                int64_t residual[2][3], uint8_t out[IMUCAL_SAMPLE_LEN])
{
    const imucal_board_config_t *c = b->cfg;
    int16_t g[3], a[3];
    uint8_t status = extra_status;
    int sat = (r->flags & IMUCAL_SENSOR_SATURATED) != 0;
    unsigned i;
    memcpy(g, r->gyro, sizeof g);
    memcpy(a, r->accel, sizeof a);
    if (!b->has_comp) {
        status |= IMUCAL_ST_NO_CAL;
    } else {
        int temp_ok = r->temp != IMUCAL_INVALID_RAW;
        double t_meas = (double)r->temp * c->temp_lsb;
        double t_use = t_meas;
        double corr[3];
        int ok[2] = {0, 0};
        unsigned s;
        /* §8.6: clamp to the calibrated range, then route. */
        if (t_use < b->comp.t_min)
            t_use = b->comp.t_min;
        if (t_use > b->comp.t_max)
            t_use = b->comp.t_max;
        for (s = 0; s < 2u; s++) {
            int16_t *axis = s ? a : g;
            double lsb = imucal_f32_widen(s ? c->accel_lsb : c->gyro_lsb); /* §8.6 */
            if (!temp_ok || !b->comp.fit_ok[s] ||
                !imucal_fit_correction(&b->comp.fit[s], t_use, corr))
                continue;
            ok[s] = 1;
            for (i = 0; i < 3u; i++)
                axis[i] = imucal_compensate_axis(axis[i], corr[i] / lsb, &residual[s][i], &sat);
        }
        if (ok[0] && ok[1])
            status |= IMUCAL_ST_COMPENSATED;
        /* OUT_OF_RANGE: a clamped temperature was used (v1.1). */
        if (temp_ok && t_use != t_meas && (ok[0] || ok[1]))
            status |= IMUCAL_ST_OUT_OF_RANGE;
    }
    if (sat)
        status |= IMUCAL_ST_SATURATED;
    imucal_put_u16(out, seq);
    imucal_put_u32(out + 2, t_us);
    put_i16(out + 6, r->temp);
    for (i = 0; i < 3u; i++) {
        put_i16(out + 8 + 2 * i, g[i]);
        put_i16(out + 14 + 2 * i, a[i]);
    }
    out[20] = status;
}

/* The reading for the sample due at t (sample clock): pulled from the HAL
 * (hal_t is what sensor_read is given), or with cfg->push_readings the
 * newest pushed reading taken at or before t, each used once. */
int imucal_bd_read_sensor(imucal_board_t *b, uint64_t t, uint64_t hal_t, imucal_reading_t *out)
{
    int found = 0;
    if (!b->cfg->push_readings)
        return b->hal->sensor_read(b->hal->ctx, hal_t, out);
    while (b->push_len > 0 && b->push_t[b->push_head] <= t) {
        *out = b->push_r[b->push_head];
        b->push_head = (uint8_t)((b->push_head + 1u) % IMUCAL_PUSH_FIFO);
        b->push_len--;
        if (found)
            b->counters.readings_skipped++; /* the IMU ran faster than the stream */
        found = 1;
    }
    return found ? IMUCAL_OK : IMUCAL_EAGAIN;
}

void imucal_board_reading(imucal_board_t *b, const imucal_reading_t *r, uint64_t t_us)
{
    uint8_t at;
    if (b->push_len == IMUCAL_PUSH_FIFO) { /* the loop fell behind: the oldest goes */
        b->push_head = (uint8_t)((b->push_head + 1u) % IMUCAL_PUSH_FIFO);
        b->push_len--;
        b->counters.readings_skipped++;
    }
    at = (uint8_t)((b->push_head + b->push_len) % IMUCAL_PUSH_FIFO);
    b->push_r[at] = *r;
    b->push_t[at] = t_us;
    b->push_len++;
}

int imucal_board_poll(imucal_board_t *b, uint64_t now_us, uint64_t sample_us)
{
    uint32_t n, keep, max_backlog, i;
    imucal_bd_advance(b, sample_us);
    imucal_bd_kick(b);
    if (b->reset_pending != IMUCAL_BD_RESET_NONE) {
        /* an ECUReset waits for its answer to leave the link: no samples */
        imucal_bd_reset_when_sent(b, now_us);
        return 0;
    }
    imucal_uds_tick(&b->uds, now_us);
    if (!b->streaming) {
        (void)imucal_board_field_run(b, now_us, sample_us, IMUCAL_FIELD_RUN_MAX);
        return imucal_board_field_due(b, now_us, b->sample_now_us, NULL, NULL) > 0;
    }
    n = imucal_board_due(b, b->sample_now_us, NULL, NULL);
    if (n == 0)
        return 0;
    max_backlog = b->cfg->max_backlog ? b->cfg->max_backlog : DEFAULT_BACKLOG;
    keep = n < max_backlog ? n : max_backlog;
    if (keep < n) {
        /* The caller fell behind: drop the oldest, seq still counts them. */
        uint32_t skip = n - keep;
        b->run_k += skip;
        b->seq = (uint16_t)(b->seq + skip);
        b->counters.samples_dropped += skip;
        b->overrun = 1;
    }
    if (keep > IMUCAL_POLL_MAX_SAMPLES)
        keep = IMUCAL_POLL_MAX_SAMPLES; /* bounded work per call; the rest next time */
    for (i = 0; i < keep; i++) {
        imucal_reading_t r;
        uint8_t sample[IMUCAL_SAMPLE_LEN];
        uint64_t t = imucal_board_sample_time(b, b->run_k);
        uint8_t extra = b->overrun ? IMUCAL_ST_OVERRUN : 0u;
        if (imucal_bd_read_sensor(b, t, t, &r) != IMUCAL_OK) {
            unsigned j;
            r.temp = (int16_t)IMUCAL_INVALID_RAW;
            for (j = 0; j < 3u; j++)
                r.gyro[j] = r.accel[j] = (int16_t)IMUCAL_INVALID_RAW;
            r.flags = 0;
        }
        b->overrun = 0;
        imucal_board_encode_sample(b, &r, b->seq, (uint32_t)(t - b->boot_sample_us), extra,
                                   b->residual, sample);
        if (b->cfg->link.send_sample(b->cfg->link.ctx, sample) != IMUCAL_OK) {
            b->counters.samples_dropped++; /* §5.6: the next one says so */
            b->overrun = 1;
        }
        b->run_k++;
        b->sent++;
        b->seq++;
        b->counters.samples++;
    }
    return imucal_board_due(b, b->sample_now_us, NULL, NULL) > 0;
}
