/* The board's field updates (§8.7): the RAM state at boot, windows, the
 * write-back, and imucal_board_field_due / _run. */
#include "fp_contract_off.h"
#include "board_priv.h"

#include <string.h>

#include "imucal/fmath.h"
#include "imucal/status.h"

#define RECORD_FLAG_FIELD 0x02u

/* §8.7 at boot: the RAM state is the running record's, counters start at 0. */
void imucal_bd_field_boot(imucal_board_t *b, const uint8_t *rec)
{
    imucal_field_t *f = &b->field;
    f->enabled = 0;
    f->have_window = 0;
    f->slot = b->active_slot;
    f->base_seq = b->active_seq;
    f->windows = f->points = f->unsaved = f->writes = 0;
    f->rate_hz = b->policy.sample_hz > 0.0 ? b->policy.sample_hz : (double)b->retained->stream_rate;
    f->next_us = f->boot_us = f->last_write_us = f->win_last_us = b->sample_now_us;
    f->k = 0;
    f->win = 0;
    imucal_window_clear(&f->w);
    imucal_est_clear(f->gyro);
    if (rec == NULL)
        return;
    {
        imucal_nvm_header_t h;
        imucal_nvm_header(rec, &h);
        imucal_bd_est_config(&h, &f->cfg);
        imucal_nvm_state(rec, 0, f->gyro);
        f->enabled = b->numerics_ok && (h.flags & RECORD_FLAG_FIELD) != 0 &&
                     imucal_field_policy_check(&b->policy, f->rate_hz) == IMUCAL_OK &&
                     imucal_est_config_check(&f->cfg) == IMUCAL_OK &&
                     imucal_est_state_check(f->gyro) == IMUCAL_OK;
    }
}

static void field_progress(void *ctx, uint32_t step_us)
{
    (void)step_us;
    imucal_bd_kick((const imucal_board_t *)ctx);
}

static int field_suspended(const imucal_board_t *b, uint64_t now_us)
{
    const imucal_uds_t *u = &b->uds;
    /* an extended session past S3 is over, request or not (the poll ends it) */
    int s3_over = now_us > u->last_request_us && now_us - u->last_request_us > IMUCAL_S3_US;
    if ((u->session != IMUCAL_SESSION_DEFAULT && !s3_over) || b->streamed)
        return 1;
    return b->host_seen && now_us >= b->host_seen_us &&
           now_us - b->host_seen_us < b->policy.host_quiet_us;
}

static uint64_t field_time(const imucal_field_t *f, uint64_t k)
{
    return f->next_us + (uint64_t)((double)k * 1e6 / f->rate_hz + 0.5);
}

static uint64_t field_due_total(const imucal_field_t *f, uint64_t sample_us)
{
    double x = (double)(sample_us - f->next_us) / 1e6 * f->rate_hz + 1e-9;
    uint64_t due = (uint64_t)x + 1u;
    return due > f->k ? due - f->k : 0u;
}

/* Write the RAM state back (rule 4): the running record with sequence + 1,
 * the new gyro state and the range widened to t_last, into the slot the
 * board does not run, CRC last; then run it. */
static void field_write(imucal_board_t *b, uint64_t t_us)
{
    imucal_field_t *f = &b->field;
    uint8_t *rec = b->stage;
    const imucal_hal_t *hal = b->hal;
    double t_last = f->gyro[IMUCAL_T_LAST];
    unsigned target, i;
    int rc;
    if (b->staged || b->active_slot == IMUCAL_NO_SLOT)
        return; /* cannot happen while no host is attached */
    if (imucal_nvm_read_slot(&b->flash, b->active_slot, rec) != IMUCAL_OK)
        return;
    imucal_put_u32(rec + 8, imucal_nvm_stored_sequence(rec) + 1u);
    {
        float lo = imucal_get_f32(rec + 48), hi = imucal_get_f32(rec + 52);
        imucal_field_widen(&lo, &hi, t_last); /* outward (v1.1.1) */
        imucal_put_f32(rec + 48, lo);
        imucal_put_f32(rec + 52, hi);
    }
    for (i = 0; i < IMUCAL_STATE_LEN; i++)
        imucal_put_f64(rec + IMUCAL_GYRO_OFFSET + 8u * i, f->gyro[i]);
    imucal_nvm_seal(rec);
    target = 1u - b->active_slot;
    b->counters.field_writes++;
    rc = imucal_nvm_commit(&b->flash, target, rec, field_progress, b);
    if (rc == IMUCAL_EPOWER) {
        b->reset_pending = IMUCAL_BD_RESET_POWER;
        return;
    }
    /* read back: a write that did not take leaves the board on its record */
    if (rc != IMUCAL_OK || imucal_nvm_read_slot(&b->flash, target, rec) != IMUCAL_OK ||
        imucal_nvm_check(rec, IMUCAL_RECORD_SIZE, b->cfg->uid) != IMUCAL_NVM_VALID)
        return;
    (void)hal;
    imucal_bd_run_record(b, (uint8_t)target, rec);
    f->writes++;
    f->unsaved = 0;
    f->last_write_us = t_us;
    f->slot = (uint8_t)target;
    f->base_seq = b->active_seq;
}

static void field_close(imucal_board_t *b)
{
    imucal_field_t *f = &b->field;
    imucal_scales_t sc;
    double t, g[3];
    int rc;
    sc.temp_lsb = b->cfg->temp_lsb;
    sc.gyro_lsb = imucal_f32_widen(b->cfg->gyro_lsb); /* IDENTITY's f32 (§8.6) */
    sc.accel_lsb = imucal_f32_widen(b->cfg->accel_lsb);
    if (!imucal_window_point(&f->w, &sc, f->rate_hz, &b->policy, &t, g))
        return;
    f->windows++;
    rc = imucal_est_add(&f->cfg, f->gyro, t, g, 1);
    if (rc > 0 && (rc & IMUCAL_EST_ACCEPTED)) {
        f->points++;
        f->unsaved++;
    }
    if (imucal_field_write_due(&b->policy, f->unsaved, f->win_last_us - f->last_write_us))
        field_write(b, f->win_last_us);
}

uint32_t imucal_board_field_due(const imucal_board_t *b, uint64_t now_us, uint64_t sample_us,
                                uint64_t *first_us, double *rate_hz)
{
    const imucal_field_t *f = &b->field;
    uint64_t due;
    if (first_us)
        *first_us = field_time(f, f->k);
    if (rate_hz)
        *rate_hz = f->rate_hz;
    if (!f->enabled || b->streaming || sample_us <= f->next_us || field_suspended(b, now_us))
        return 0;
    due = field_due_total(f, sample_us);
    return due > 0xFFFFFFFFu ? 0xFFFFFFFFu : (uint32_t)due;
}

uint32_t imucal_board_field_run(imucal_board_t *b, uint64_t now_us, uint64_t sample_us,
                                uint32_t max_n)
{
    imucal_field_t *f = &b->field;
    uint64_t due, i;
    imucal_bd_advance(b, sample_us);
    sample_us = b->sample_now_us;
    /* S3 ends here too, as in the poll: a port (or the host library) may run
     * the field loop on its own, and the session's end discards a staged
     * record (§5.10), which would otherwise hold off the write-back */
    imucal_uds_tick(&b->uds, now_us);
    if (!f->enabled || b->streaming || sample_us <= f->next_us)
        return 0;
    if (field_suspended(b, now_us)) {
        /* the host's visit is skipped: no sample of it, no window across it */
        f->next_us = sample_us;
        f->k = 0;
        f->have_window = 0;
        return 0;
    }
    due = field_due_total(f, sample_us);
    if (due > max_n)
        due = max_n;
    if (due > IMUCAL_FIELD_RUN_MAX)
        due = IMUCAL_FIELD_RUN_MAX; /* bounded work per call */
    for (i = 0; i < due; i++) {
        imucal_reading_t r;
        uint64_t t = field_time(f, f->k);
        uint64_t idx = (t - f->boot_us) / b->policy.window_us;
        int ok = imucal_bd_read_sensor(b, t, t - f->boot_us, &r) == IMUCAL_OK;
        if (f->have_window && idx != f->win) {
            field_close(b);
            if (b->reset_pending)
                break; /* power lost in the write */
        }
        if (!f->have_window || idx != f->win) {
            f->win = idx;
            f->have_window = 1;
            imucal_window_clear(&f->w);
        }
        imucal_window_add(&f->w, &r, ok);
        f->win_last_us = t;
        f->k++;
        if ((i & 63u) == 63u)
            imucal_bd_kick(b);
    }
    imucal_bd_do_reset(b, now_us);
    return (uint32_t)i;
}
