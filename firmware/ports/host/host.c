#include "imucal_host.h"

#include <string.h>

#include "imucal/status.h"

static imucal_host_t *host_of(void *ctx)
{
    return (imucal_host_t *)ctx;
}

static void put_out(imucal_host_t *h, const uint8_t *data, size_t len)
{
    size_t room = IMUCAL_HOST_TX_CAP - h->tx_len;
    if (len > room) {
        h->tx_overflow += (uint32_t)(len - room);
        len = room;
    }
    memcpy(h->tx + h->tx_len, data, len);
    h->tx_len += (uint32_t)len;
}

/* The UART link's transmitter: polled (the bytes go out and the transfer
 * completes at once), or, with imucal_host_uart_dma, a DMA channel that owns
 * the bytes until imucal_host_uart_complete. */
static void uart_tx(void *ctx, const uint8_t *data, size_t len)
{
    imucal_host_t *h = host_of(ctx);
    if (h->uart_dma) {
        h->dma_data = data;
        h->dma_len = len;
        return;
    }
    put_out(h, data, len);
    imucal_uart_link_tx_done(&h->uart);
}

/* The rules of one emulated part (imucal_host.h). */
typedef struct {
    uint32_t unit, erase_unit, region, counter_len, erase_us, program_us;
    uint8_t once, ecc;
} part_t;

static const part_t PARTS[] = {
    /* PLAIN */ {4u, 0u, IMUCAL_HOST_SLOT_REGION, IMUCAL_HOST_COUNTER_LEN, 0u, 0u, 0, 0},
    /* F4 */ {4u, 16384u, 16384u, 16384u, 500000u, 100u, 0, 0},
    /* G4 */ {8u, 2048u, 4096u, 2048u, 25000u, 90u, 1, 1},
    /* H7 */ {32u, 131072u, 131072u, 131072u, 2000000u, 200u, 1, 1},
};
#define N_PARTS (sizeof PARTS / sizeof PARTS[0])

static const part_t *part_of(const imucal_host_t *h)
{
    return &PARTS[h->part];
}

static int in_flash(const imucal_host_t *h, uint32_t addr, size_t len)
{
    return addr <= h->flash_len && len <= h->flash_len - addr;
}

/* One more flash step; 1 when power is lost at this one. */
static int power_lost_now(imucal_host_t *h)
{
    uint32_t step = h->flash_steps++;
    if (h->power_step_armed && step == h->power_step) {
        h->power_step_armed = 0;
        return 1;
    }
    return 0;
}

static int hal_flash_read(void *ctx, uint32_t addr, uint8_t *buf, size_t len)
{
    imucal_host_t *h = host_of(ctx);
    size_t g;
    if (!in_flash(h, addr, len))
        return IMUCAL_EINVAL;
    memcpy(buf, h->flash + addr, len);
    if (part_of(h)->ecc && len > 0)
        for (g = addr / 4u; g <= (addr + len - 1u) / 4u; g++)
            if (h->flash_meta[g] & IMUCAL_HOST_META_TORN)
                return IMUCAL_EECC;
    return IMUCAL_OK;
}

static int is_slot(const imucal_host_t *h, uint32_t addr)
{
    return addr < h->layout.counter_addr;
}

static int hal_flash_erase(void *ctx, uint32_t addr, size_t len)
{
    imucal_host_t *h = host_of(ctx);
    const part_t *pt = part_of(h);
    size_t i;
    if (!in_flash(h, addr, len) || (pt->erase_unit && (addr % pt->erase_unit ||
                                                       len != pt->erase_unit)))
        return IMUCAL_EINVAL;
    h->now_us += pt->erase_us;
    if (power_lost_now(h)) {
        /* half erased: bits partly back to 1, nothing reliable */
        for (i = 0; i < len; i++)
            h->flash[addr + i] |= i < len / 2u ? 0xFFu : 0x0Fu;
        for (i = 0; i < len / 4u; i++)
            h->flash_meta[addr / 4u + i] =
                (uint8_t)(IMUCAL_HOST_META_PROGRAMMED | (pt->ecc ? IMUCAL_HOST_META_TORN : 0u));
        return IMUCAL_EPOWER;
    }
    memset(h->flash + addr, 0xFF, len);
    memset(h->flash_meta + addr / 4u, 0, len / 4u);
    if ((addr == h->layout.slot_addr[0] || addr == h->layout.slot_addr[1]) &&
        h->fault_count > 0 && h->fault_mode != IMUCAL_HOST_FAULT_NONE) {
        h->fault_count--;
        h->fault_armed = 1;
        h->fault_budget = h->fault_after;
    }
    return IMUCAL_OK;
}

/* Program one unit at addr (n of its bytes land; the rest is lost). */
static void program_unit(imucal_host_t *h, uint32_t addr, const uint8_t *data, uint32_t n,
                         uint8_t meta)
{
    uint32_t i, u = part_of(h)->unit;
    for (i = 0; i < n; i++)
        h->flash[addr + i] &= data[i]; /* NOR: bits only go 1 -> 0 */
    for (i = 0; i < u / 4u; i++)
        h->flash_meta[addr / 4u + i] = meta;
}

static int hal_flash_program(void *ctx, uint32_t addr, const uint8_t *data, size_t len)
{
    imucal_host_t *h = host_of(ctx);
    const part_t *pt = part_of(h);
    uint32_t off, u = pt->unit;
    if (!in_flash(h, addr, len) || addr % u != 0 || len % u != 0)
        return IMUCAL_EINVAL; /* PGAERR / PGSERR */
    for (off = 0; off < len; off += u) {
        uint32_t n = u, g;
        int rc = IMUCAL_OK;
        if (pt->once)
            for (g = 0; g < u / 4u; g++)
                if (h->flash_meta[(addr + off) / 4u + g] & IMUCAL_HOST_META_PROGRAMMED)
                    return IMUCAL_EFLASH; /* PROGERR: not erased */
        if (is_slot(h, addr) && h->fault_armed) {
            if (h->fault_budget < u) {
                n = h->fault_budget;
                rc = h->fault_mode == IMUCAL_HOST_FAULT_POWER ? IMUCAL_EPOWER : IMUCAL_EFLASH;
                h->fault_armed = 0;
            }
            h->fault_budget -= n;
        }
        h->now_us += pt->program_us;
        if (rc == IMUCAL_OK && power_lost_now(h)) {
            n = u / 2u;
            rc = IMUCAL_EPOWER;
        }
        program_unit(h, addr + off, data + off, n,
                     (uint8_t)(IMUCAL_HOST_META_PROGRAMMED |
                               (n < u && pt->ecc ? IMUCAL_HOST_META_TORN : 0u)));
        if (rc != IMUCAL_OK)
            return rc;
    }
    return IMUCAL_OK;
}

static void hal_kick(void *ctx)
{
    host_of(ctx)->kicks++;
}

static uint64_t hal_now(void *ctx)
{
    return host_of(ctx)->now_us;
}

static int hal_sensor_read(void *ctx, uint64_t t_us, imucal_reading_t *out)
{
    imucal_host_t *h = host_of(ctx);
    (void)t_us;
    if (h->q_len == 0) {
        h->reads_missing++;
        return IMUCAL_EAGAIN;
    }
    *out = h->queue[h->q_head];
    h->q_head = (h->q_head + 1u) % IMUCAL_HOST_QUEUE;
    h->q_len--;
    return IMUCAL_OK;
}

static void hal_reset(void *ctx, imucal_reset_kind_t kind)
{
    imucal_host_t *h = host_of(ctx);
    h->resets++;
    if (kind == IMUCAL_RESET_POWER_LOST)
        h->power_losses++;
    h->q_len = 0; /* the sensor pipeline restarts */
    h->fault_armed = 0;
    if (h->link_mode == IMUCAL_HOST_LINK_CAN)
        imucal_isotp_init(&h->can.tp, &h->can.tp_cfg); /* its RAM is gone too */
}

static uint64_t splitmix64(uint64_t *s)
{
    uint64_t z = (*s += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}

static void hal_random(void *ctx, uint8_t *buf, size_t len)
{
    imucal_host_t *h = host_of(ctx);
    size_t i;
    if (h->random_fn) {
        h->random_fn(h->random_ctx, buf, len);
        return;
    }
    for (i = 0; i < len; i++) {
        if (i % 8u == 0) {
            uint64_t v = splitmix64(&h->rng);
            size_t k;
            for (k = 0; k < 8u && i + k < len; k++)
                buf[i + k] = (uint8_t)(v >> (8u * k));
        }
    }
}

static void raw_item(imucal_host_t *h, uint8_t kind, const uint8_t *data, size_t len)
{
    uint8_t head[3];
    head[0] = kind;
    head[1] = (uint8_t)len;
    head[2] = (uint8_t)(len >> 8);
    put_out(h, head, 3);
    put_out(h, data, len);
}

static int link_uds(void *ctx, const uint8_t *resp, size_t len)
{
    imucal_host_t *h = host_of(ctx);
    uint64_t gap = h->now_us - h->answer_mark_us;
    if (h->answers == 0)
        h->first_answer_us = gap;
    if (gap > h->max_answer_gap_us)
        h->max_answer_gap_us = gap;
    h->answers++;
    h->answer_mark_us = h->now_us;
    raw_item(h, 1, resp, len);
    return IMUCAL_OK;
}

static int link_sample(void *ctx, const uint8_t sample[IMUCAL_SAMPLE_LEN])
{
    raw_item(host_of(ctx), 2, sample, IMUCAL_SAMPLE_LEN);
    return IMUCAL_OK;
}

/* CAN: each frame as an item of kind 3: id u16 LE + 8 data bytes. The
 * controller refuses frames while can_refuse is above 0 (a full mailbox). */
static int host_can_tx(void *ctx, uint32_t id, const uint8_t data[8])
{
    imucal_host_t *h = host_of(ctx);
    uint8_t item[10];
    if (h->can_refuse > 0) {
        h->can_refuse--;
        return IMUCAL_EAGAIN;
    }
    item[0] = (uint8_t)id;
    item[1] = (uint8_t)(id >> 8);
    memcpy(item + 2, data, 8);
    raw_item(h, 3, item, sizeof item);
    return IMUCAL_OK;
}

/* IMUCAL_HOST_CAN_RAW_SAMPLES: link_ctx is the CAN link, whose ctx is h. */
static int can_raw_sample(void *ctx, const uint8_t sample[IMUCAL_SAMPLE_LEN])
{
    return link_sample(((imucal_can_link_t *)ctx)->ctx, sample);
}

int imucal_host_set_can(imucal_host_t *h, uint16_t node_id, uint32_t flags)
{
    int rc = imucal_can_link_init(&h->can, &h->cfg, node_id, host_can_tx, h);
    if (rc != IMUCAL_OK)
        return rc;
    if (flags & IMUCAL_HOST_CAN_RAW_SAMPLES)
        h->cfg.link.send_sample = can_raw_sample;
    imucal_can_link_bind(&h->can, &h->board);
    h->link_mode = IMUCAL_HOST_LINK_CAN;
    return IMUCAL_OK;
}

void imucal_host_can_rx(imucal_host_t *h, uint32_t id, const uint8_t *data, size_t dlc,
                        uint64_t now_us, uint64_t sample_us)
{
    h->now_us = now_us;
    imucal_can_link_rx(&h->can, id, data, dlc, now_us, sample_us);
}

void imucal_host_can_poll(imucal_host_t *h, uint64_t now_us)
{
    h->now_us = now_us;
    imucal_can_link_poll(&h->can, now_us);
}

int imucal_host_can_busy(const imucal_host_t *h)
{
    return h->link_mode == IMUCAL_HOST_LINK_CAN &&
           (imucal_isotp_busy(&h->can.tp) || h->can.tp.rx_active);
}

void imucal_host_can_refuse(imucal_host_t *h, uint32_t frames)
{
    h->can_refuse = frames;
}

uint32_t imucal_host_part_flash_len(uint32_t part)
{
    if (part >= N_PARTS)
        return 0;
    return 2u * PARTS[part].region + PARTS[part].counter_len;
}

/* Use part on mem/meta: the layout, both slots (erased or programmed as the
 * core would: body, then the CRC unit) and the counter. */
static int lay_out(imucal_host_t *h, uint32_t part, uint8_t *mem, uint32_t mem_len,
                   uint8_t *meta, uint32_t meta_len, const uint8_t *slot_a,
                   const uint8_t *slot_b, uint32_t write_count)
{
    const part_t *pt;
    imucal_flash_t f;
    const uint8_t *recs[2];
    unsigned i;
    int rc;
    if (part >= N_PARTS || mem == NULL || meta == NULL ||
        mem_len < imucal_host_part_flash_len(part) || meta_len < mem_len / 4u)
        return IMUCAL_EINVAL;
    pt = &PARTS[part];
    h->part = part;
    h->flash = mem;
    h->flash_len = mem_len;
    h->flash_meta = meta;
    memset(mem, 0xFF, mem_len);
    memset(meta, 0, mem_len / 4u);
    memset(&h->layout, 0, sizeof h->layout);
    h->layout.slot_addr[0] = 0;
    h->layout.slot_addr[1] = pt->region;
    h->layout.slot_erase_len = pt->region;
    h->layout.counter_addr = 2u * pt->region;
    h->layout.counter_len = pt->counter_len;
    h->layout.erase_time_us = pt->erase_us;
    h->layout.program_unit = pt->unit;
    h->layout.erase_unit = pt->erase_unit;
    h->layout.program_time_us = pt->program_us;
    rc = imucal_nvm_layout_check(&h->layout);
    if (rc != IMUCAL_OK)
        return rc;
    f.hal = &h->hal;
    f.layout = &h->layout;
    recs[0] = slot_a;
    recs[1] = slot_b;
    for (i = 0; i < 2u; i++)
        if (recs[i] && (rc = imucal_nvm_commit(&f, i, recs[i], NULL, NULL)) != IMUCAL_OK)
            return rc;
    return imucal_nvm_set_write_count(&f, write_count);
}

int imucal_host_set_flash(imucal_host_t *h, uint32_t part, uint8_t *mem, uint32_t mem_len,
                          uint8_t *meta, uint32_t meta_len, const uint8_t *slot_a,
                          const uint8_t *slot_b, uint32_t write_count)
{
    uint64_t now = h->now_us;
    int rc = lay_out(h, part, mem, mem_len, meta, meta_len, slot_a, slot_b, write_count);
    if (rc != IMUCAL_OK)
        return rc;
    h->now_us = now; /* laying out is the factory's time, not the board's */
    h->flash_steps = 0;
    return imucal_board_init(&h->board, &h->cfg, &h->hal, &h->layout, &h->retained, now, now);
}

void imucal_host_arm_power_step(imucal_host_t *h, uint32_t k)
{
    h->flash_steps = 0;
    h->power_step = k;
    h->power_step_armed = 1;
}

size_t imucal_host_sizeof(void)
{
    return sizeof(imucal_host_t);
}

size_t imucal_host_sizeof_rx(void)
{
    return sizeof(imucal_rx_t);
}

size_t imucal_host_sizeof_board(void)
{
    return sizeof(imucal_board_t);
}

int imucal_host_init(imucal_host_t *h, const imucal_host_identity_t *id, const uint8_t *secret,
                     size_t secret_len, const uint8_t *slot_a, const uint8_t *slot_b,
                     uint32_t write_count, uint64_t rng_seed, uint64_t now_us,
                     uint64_t sample_us)
{
    int rc;
    if (h == NULL || id == NULL || secret == NULL || secret_len > IMUCAL_HOST_MAX_SECRET)
        return IMUCAL_EINVAL;
    memset(h, 0, sizeof *h);
    memcpy(h->secret, secret, secret_len);
    h->rng = rng_seed;
    h->now_us = now_us;
    h->hal.flash_read = hal_flash_read;
    h->hal.flash_erase = hal_flash_erase;
    h->hal.flash_program = hal_flash_program;
    h->hal.now_us = hal_now;
    h->hal.sensor_read = hal_sensor_read;
    h->hal.reset = hal_reset;
    h->hal.random = hal_random;
    h->hal.ctx = h;
    h->hal.kick = hal_kick;
    rc = lay_out(h, IMUCAL_HOST_PART_PLAIN, h->flash_mem, sizeof h->flash_mem,
                 h->flash_meta_mem, sizeof h->flash_meta_mem, slot_a, slot_b, write_count);
    if (rc != IMUCAL_OK)
        return rc;
    memcpy(h->cfg.uid, id->uid, 12);
    memcpy(h->cfg.serial, id->serial, 16);
    h->cfg.hw_version = id->hw_version;
    memcpy(h->cfg.fw_version, id->fw_version, 3);
    h->cfg.node_id = id->node_id;
    h->cfg.gyro_lsb = id->gyro_lsb;
    h->cfg.accel_lsb = id->accel_lsb;
    h->cfg.temp_lsb = id->temp_lsb;
    h->cfg.max_rate = id->max_rate;
    h->cfg.product_id = id->product_id;
    memcpy(h->cfg.model, id->model, 16);
    h->cfg.secret = h->secret;
    h->cfg.secret_len = secret_len;
    h->cfg.max_backlog = id->max_backlog;
    h->cfg.boot_busy_us = id->boot_busy_us;
    h->cfg.power_off_us = id->power_off_us;
    rc = imucal_uart_link_init(&h->uart, &h->cfg, h->uart_queue, sizeof h->uart_queue, uart_tx, h);
    if (rc != IMUCAL_OK)
        return rc;
    imucal_uart_link_bind(&h->uart, &h->board);
    return imucal_board_init(&h->board, &h->cfg, &h->hal, &h->layout, &h->retained, now_us,
                             sample_us);
}

void imucal_host_set_random(imucal_host_t *h, imucal_host_random_fn fn, void *ctx)
{
    h->random_fn = fn;
    h->random_ctx = ctx;
}

void imucal_host_set_link(imucal_host_t *h, uint32_t mode)
{
    h->link_mode = mode;
    if (mode == IMUCAL_HOST_LINK_RAW) {
        h->cfg.link.send_uds = link_uds;
        h->cfg.link.send_sample = link_sample;
        h->cfg.link.busy = NULL;
        h->cfg.link.ctx = h;
    } else {
        /* back to UART framing: a fresh link (nothing is queued between calls) */
        (void)imucal_uart_link_init(&h->uart, &h->cfg, h->uart_queue, sizeof h->uart_queue,
                                    uart_tx, h);
        imucal_uart_link_bind(&h->uart, &h->board);
    }
}

/* Bytes from the station go to the UART link on every link mode: its LINK_NAKs
 * stay UART frames, its requests are answered through the board's link. */
void imucal_host_rx(imucal_host_t *h, const uint8_t *data, size_t len, uint64_t now_us,
                    uint64_t sample_us)
{
    h->now_us = now_us;
    imucal_uart_link_rx(&h->uart, data, len, now_us, sample_us);
}

void imucal_host_uart_dma(imucal_host_t *h, int on)
{
    h->uart_dma = on != 0;
}

uint32_t imucal_host_uart_complete(imucal_host_t *h)
{
    uint32_t n = (uint32_t)h->dma_len;
    if (h->dma_data == NULL)
        return 0;
    put_out(h, h->dma_data, h->dma_len);
    h->dma_data = NULL;
    h->dma_len = 0;
    imucal_uart_link_tx_done(&h->uart); /* what the DMA's transfer-complete ISR does */
    imucal_uart_link_poll(&h->uart);    /* and the main loop after it */
    return n;
}

void imucal_host_request(imucal_host_t *h, const uint8_t *req, size_t len, uint64_t now_us,
                         uint64_t sample_us)
{
    h->now_us = now_us;
    h->answer_mark_us = now_us;
    h->answers = 0;
    h->first_answer_us = h->max_answer_gap_us = 0;
    imucal_board_request(&h->board, req, len, now_us, sample_us);
}

void imucal_host_poll(imucal_host_t *h, uint64_t now_us, uint64_t sample_us)
{
    h->now_us = now_us;
    while (imucal_board_poll(&h->board, now_us, sample_us)) {
        /* the core does bounded work per poll; the host loop runs it dry */
    }
}

uint32_t imucal_host_due(const imucal_host_t *h, uint64_t sample_us, uint64_t *first_us,
                         uint32_t *rate)
{
    uint64_t step = 0;
    uint32_t n = imucal_board_due(&h->board, sample_us, first_us, &step);
    if (rate)
        *rate = (uint32_t)step;
    return n;
}

uint64_t imucal_host_sample_time(const imucal_host_t *h, uint64_t k)
{
    return imucal_board_sample_time(&h->board, k);
}

uint64_t imucal_host_run_k(const imucal_host_t *h)
{
    return h->board.run_k;
}

uint32_t imucal_host_push_readings(imucal_host_t *h, const imucal_reading_t *r, uint32_t n)
{
    uint32_t i;
    for (i = 0; i < n && h->q_len < IMUCAL_HOST_QUEUE; i++) {
        h->queue[(h->q_head + h->q_len) % IMUCAL_HOST_QUEUE] = r[i];
        h->q_len++;
    }
    return i;
}

uint32_t imucal_host_take(imucal_host_t *h, uint8_t *out, uint32_t cap)
{
    uint32_t n = h->tx_len < cap ? h->tx_len : cap;
    memcpy(out, h->tx, n);
    memmove(h->tx, h->tx + n, h->tx_len - n);
    h->tx_len -= n;
    return n;
}

uint32_t imucal_host_pending_output(const imucal_host_t *h)
{
    return h->tx_len;
}

int imucal_host_read_slot(imucal_host_t *h, unsigned slot, uint8_t *out)
{
    return imucal_nvm_read_slot(&h->board.flash, slot, out);
}

uint32_t imucal_host_write_count(imucal_host_t *h)
{
    uint32_t n = 0;
    (void)imucal_nvm_write_count(&h->board.flash, &n);
    return n;
}

void imucal_host_arm_fault(imucal_host_t *h, int mode, uint32_t after, uint32_t count)
{
    h->fault_mode = mode;
    h->fault_after = after;
    h->fault_count = count;
    h->fault_armed = 0;
}

void imucal_host_set_field_policy(imucal_host_t *h, const imucal_field_policy_t *p)
{
    imucal_board_t *b = &h->board;
    if (p)
        b->policy = *p;
    else
        imucal_field_policy_default(&b->policy);
    b->field.rate_hz = b->policy.sample_hz > 0.0 ? b->policy.sample_hz
                                                 : (double)b->retained->stream_rate;
    if (imucal_field_policy_check(&b->policy, b->field.rate_hz) != IMUCAL_OK)
        b->field.enabled = 0; /* as the boot would have decided */
}

uint32_t imucal_host_field_due(const imucal_host_t *h, uint64_t now_us, uint64_t sample_us,
                               uint64_t *first_us, double *rate_hz)
{
    return imucal_board_field_due(&h->board, now_us, sample_us, first_us, rate_hz);
}

uint32_t imucal_host_field_run(imucal_host_t *h, uint64_t now_us, uint64_t sample_us,
                               uint32_t max_n)
{
    uint32_t done = 0;
    h->now_us = now_us;
    for (;;) { /* the core takes at most IMUCAL_FIELD_RUN_MAX per call */
        uint32_t want = max_n - done, got;
        if (want > IMUCAL_FIELD_RUN_MAX)
            want = IMUCAL_FIELD_RUN_MAX;
        got = imucal_board_field_run(&h->board, now_us, sample_us, want);
        done += got;
        if (got < want || want == 0 || done == max_n)
            return done;
    }
}

void imucal_host_power_cycle(imucal_host_t *h, uint64_t now_us, uint64_t sample_us)
{
    h->now_us = now_us;
    h->q_len = 0;
    if (h->link_mode == IMUCAL_HOST_LINK_CAN)
        imucal_isotp_init(&h->can.tp, &h->can.tp_cfg);
    imucal_board_power_cycle(&h->board, now_us, sample_us);
}

void imucal_host_encode_sample(const imucal_host_t *h, const imucal_reading_t *r, uint16_t seq,
                               uint32_t t_us, uint8_t extra, uint8_t *out)
{
    int64_t residual[2][3]; /* a copy: this call has no side effects */
    memcpy(residual, h->board.residual, sizeof residual);
    imucal_board_encode_sample(&h->board, r, seq, t_us, extra, residual, out);
}

void imucal_host_status(const imucal_host_t *h, imucal_host_status_t *o)
{
    const imucal_board_t *b = &h->board;
    memset(o, 0, sizeof *o);
    o->session = b->uds.session;
    o->unlocked = b->uds.unlocked;
    o->streaming = b->streaming;
    o->active_slot = b->active_slot;
    o->staged = b->staged;
    o->lockout = b->uds.lockout;
    o->has_comp = b->has_comp;
    o->attempts = b->retained->attempts;
    o->boots = b->counters.boots;
    o->sent = b->sent;
    o->resets = h->resets;
    o->power_losses = h->power_losses;
    o->samples = b->counters.samples;
    o->samples_dropped = b->counters.samples_dropped;
    o->run_rate = b->run_rate;
    o->stream_rate = b->retained->stream_rate;
    o->seq = b->seq;
    o->rx_frames = h->uart.rx.stats.frames;
    o->rx_oversize = h->uart.rx.stats.oversize;
    o->rx_cobs = h->uart.rx.stats.cobs;
    o->rx_short = h->uart.rx.stats.short_;
    o->rx_crc = h->uart.rx.stats.crc;
    o->rx_bytes = h->uart.rx.stats.bytes_in;
    o->unknown_type = h->uart.stats.unknown_type;
    o->bad_length = h->uart.stats.bad_length;
    o->host_samples = h->uart.stats.host_samples;
    o->uds_requests = b->counters.uds;
    o->naks = h->uart.stats.naks;
    o->field_writes = b->counters.field_writes;
    o->commits = b->counters.commits;
    o->flash_failures = b->counters.flash_failures;
}
