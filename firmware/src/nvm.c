#include "imucal/nvm.h"

#include <string.h>

#include "imucal/crc.h"
#include "imucal/fmath.h"
#include "imucal/status.h"

static const uint8_t MAGIC[4] = {0x49, 0x4D, 0x55, 0x43}; /* "IMUC" */

static int values_ok(const uint8_t *rec)
{
    unsigned i, s;
    float t_min, t_max;
    for (i = 0; i < 8u; i++)
        if (!imucal_isfinite_f(imucal_get_f32(rec + 28u + 4u * i)))
            return 0;
    for (s = 0; s < 2u; s++) {
        const uint8_t *st = rec + (s ? IMUCAL_ACCEL_OFFSET : IMUCAL_GYRO_OFFSET);
        for (i = 0; i < 35u; i++) {
            double v = imucal_get_f64(st + 8u * i);
            if (i == 34u) {
                if (!imucal_isfinite(v) && !imucal_isnan(v))
                    return 0; /* t_last may be NaN, never +-inf */
            } else if (!imucal_isfinite(v)) {
                return 0;
            }
        }
    }
    t_min = imucal_get_f32(rec + 48u);
    t_max = imucal_get_f32(rec + 52u);
    return !((double)t_min > (double)t_max);
}

static int station_id_ok(const uint8_t *sid)
{
    size_t end = IMUCAL_STATION_ID_LEN, i;
    while (end > 0 && sid[end - 1u] == 0)
        end--; /* NUL padding */
    for (i = 0; i < end; i++)
        if (sid[i] == 0 || sid[i] >= 0x80u)
            return 0;
    return 1;
}

imucal_nvm_reason_t imucal_nvm_check(const uint8_t *data, size_t len,
                                     const uint8_t uid[IMUCAL_UID_LEN])
{
    size_t i;
    if (len != IMUCAL_RECORD_SIZE)
        return IMUCAL_NVM_BAD_LENGTH;
    for (i = 0; i < len && data[i] == 0xFFu; i++) {
    }
    if (i == len)
        return IMUCAL_NVM_ERASED;
    if (memcmp(data, MAGIC, 4) != 0)
        return IMUCAL_NVM_BAD_MAGIC;
    if (imucal_get_u16(data + 4) != IMUCAL_LAYOUT_VERSION)
        return IMUCAL_NVM_BAD_LAYOUT;
    if (imucal_get_u16(data + 6) != IMUCAL_RECORD_SIZE)
        return IMUCAL_NVM_BAD_LENGTH;
    if (imucal_get_u32(data + IMUCAL_BODY_SIZE) != imucal_nvm_record_crc(data))
        return IMUCAL_NVM_BAD_CRC;
    if (uid != NULL && memcmp(data + 12, uid, IMUCAL_UID_LEN) != 0)
        return IMUCAL_NVM_BAD_UID;
    if (!station_id_ok(data + 68))
        return IMUCAL_NVM_BAD_STATION_ID;
    if (!values_ok(data))
        return IMUCAL_NVM_BAD_VALUES;
    return IMUCAL_NVM_VALID;
}

void imucal_nvm_header(const uint8_t rec[IMUCAL_RECORD_SIZE], imucal_nvm_header_t *h)
{
    h->sequence = imucal_get_u32(rec + 8);
    h->model = rec[24];
    h->flags = rec[25];
    h->breakpoint = imucal_get_f32(rec + 28);
    h->t_ref = imucal_get_f32(rec + 32);
    h->min_dt = imucal_get_f32(rec + 36);
    h->n_cap = imucal_get_f32(rec + 40);
    h->decay = imucal_get_f32(rec + 44);
    h->t_min = imucal_get_f32(rec + 48);
    h->t_max = imucal_get_f32(rec + 52);
    h->min_spread = imucal_get_f32(rec + 56);
    h->cal_time = imucal_get_u64(rec + 60);
}

void imucal_nvm_state(const uint8_t rec[IMUCAL_RECORD_SIZE], unsigned sensor, double state[35])
{
    const uint8_t *p = rec + (sensor ? IMUCAL_ACCEL_OFFSET : IMUCAL_GYRO_OFFSET);
    unsigned i;
    for (i = 0; i < 35u; i++)
        state[i] = imucal_get_f64(p + 8u * i);
}

uint32_t imucal_nvm_stored_sequence(const uint8_t rec[IMUCAL_RECORD_SIZE])
{
    return imucal_get_u32(rec + 8);
}

uint32_t imucal_nvm_record_crc(const uint8_t rec[IMUCAL_RECORD_SIZE])
{
    return imucal_crc32(rec, IMUCAL_BODY_SIZE);
}

void imucal_nvm_seal(uint8_t rec[IMUCAL_RECORD_SIZE])
{
    imucal_put_u32(rec + IMUCAL_BODY_SIZE, imucal_nvm_record_crc(rec));
}

int imucal_seq_newer(uint32_t a, uint32_t b)
{
    uint32_t d = a - b;
    return d != 0 && d < 0x80000000u;
}

uint8_t imucal_nvm_select(int a_valid, uint32_t a_seq, int b_valid, uint32_t b_seq)
{
    if (a_valid && b_valid)
        return imucal_seq_newer(b_seq, a_seq) ? 1u : 0u;
    if (a_valid)
        return 0u;
    if (b_valid)
        return 1u;
    return IMUCAL_NO_SLOT;
}

int imucal_nvm_read_slot(const imucal_flash_t *f, unsigned slot, uint8_t out[IMUCAL_RECORD_SIZE])
{
    if (slot > 1u)
        return IMUCAL_EINVAL;
    return f->hal->flash_read(f->hal->ctx, f->layout->slot_addr[slot], out, IMUCAL_RECORD_SIZE);
}

/* The counter region is a log of u32 words written in order; the last
 * programmed one holds the count. Returns the index of the first erased
 * word (counter_len / 4 when full) and the count. */
static int counter_scan(const imucal_flash_t *f, uint32_t *next, uint32_t *count)
{
    uint32_t words = f->layout->counter_len / 4u, i;
    *count = 0;
    for (i = 0; i < words; i++) {
        uint8_t w[4];
        uint32_t v;
        int rc = f->hal->flash_read(f->hal->ctx, f->layout->counter_addr + 4u * i, w, 4);
        if (rc != IMUCAL_OK)
            return rc;
        v = imucal_get_u32(w);
        if (v == 0xFFFFFFFFu)
            break;
        *count = v;
    }
    *next = i;
    return IMUCAL_OK;
}

int imucal_nvm_write_count(const imucal_flash_t *f, uint32_t *count)
{
    uint32_t next;
    return counter_scan(f, &next, count);
}

static int counter_put(const imucal_flash_t *f, uint32_t next, uint32_t value)
{
    uint8_t w[4];
    int rc;
    if (next >= f->layout->counter_len / 4u) {
        rc = f->hal->flash_erase(f->hal->ctx, f->layout->counter_addr, f->layout->counter_len);
        if (rc != IMUCAL_OK)
            return rc;
        next = 0;
    }
    imucal_put_u32(w, value);
    return f->hal->flash_program(f->hal->ctx, f->layout->counter_addr + 4u * next, w, 4);
}

int imucal_nvm_set_write_count(const imucal_flash_t *f, uint32_t count)
{
    int rc = f->hal->flash_erase(f->hal->ctx, f->layout->counter_addr, f->layout->counter_len);
    if (rc != IMUCAL_OK)
        return rc;
    return count ? counter_put(f, 0, count) : IMUCAL_OK;
}

int imucal_nvm_commit(const imucal_flash_t *f, unsigned slot,
                      const uint8_t rec[IMUCAL_RECORD_SIZE], imucal_progress_fn progress,
                      void *ctx)
{
    const imucal_hal_t *hal = f->hal;
    uint32_t base, next, count, off;
    int rc;
    if (slot > 1u)
        return IMUCAL_EINVAL;
    base = f->layout->slot_addr[slot];
    /* The wear counter counts commits that started, torn or not. */
    rc = counter_scan(f, &next, &count);
    if (rc == IMUCAL_OK)
        rc = counter_put(f, next, count + 1u);
    if (rc != IMUCAL_OK)
        return rc;
    if (progress)
        progress(ctx);
    rc = hal->flash_erase(hal->ctx, base, f->layout->slot_erase_len);
    if (rc != IMUCAL_OK)
        return rc;
    for (off = 0; off < IMUCAL_BODY_SIZE; off += IMUCAL_NVM_CHUNK) {
        uint32_t n = IMUCAL_BODY_SIZE - off;
        if (n > IMUCAL_NVM_CHUNK)
            n = IMUCAL_NVM_CHUNK;
        if (progress)
            progress(ctx);
        rc = hal->flash_program(hal->ctx, base + off, rec + off, n);
        if (rc != IMUCAL_OK)
            return rc;
    }
    if (progress)
        progress(ctx);
    /* The CRC last: until these 4 bytes land the slot cannot be valid. */
    return hal->flash_program(hal->ctx, base + IMUCAL_BODY_SIZE, rec + IMUCAL_BODY_SIZE, 4);
}
