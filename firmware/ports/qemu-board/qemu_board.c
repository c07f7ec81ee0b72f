/* The board side the QEMU ports share: see qemu_board.h. */
#include "qemu_board.h"

#include <string.h>

#include "imucal/fmath.h"
#include "imucal/framing.h"
#include "imucal/sha256.h"
#include "imucal/status.h"
#include "imucal/uart_link.h"

#define SLOT_REGION 0x1000u
#define COUNTER_LEN 0x100u
#define FLASH_MAGIC 0x464D5549u /* "IUMF": this emulated flash was formatted */
#define FEED_FIFO 64u
#define FEED_TYPE 0x10u
#define FEED_USED 0x12u
#define NO_READING 0xFFFFFFFFu

/* The demo product secret of mocks.fleet (DEMO_SECRET): not for production. */
static const uint8_t demo_secret[32] = "IMUCAL demo secret, not for prod";

static const qemu_port_t *port;
static imucal_board_t board;
static uint64_t clock_speed = 1u;
static imucal_board_config_t cfg;
static imucal_uart_link_t link;
static uint8_t link_queue[IMUCAL_UART_LINK_MIN_BUF]; /* polled: one frame at a time */
static imucal_rx_t feed_rx;
static imucal_reading_t fifo[FEED_FIFO];
static uint32_t fifo_no[FEED_FIFO]; /* each queued reading's number */
static uint32_t fifo_head, fifo_len, feed_ignored, last_no = NO_READING;
static int feed_report; /* a numbered reading has arrived since boot */
static imucal_reading_t last;
static int have_last;
static uint32_t entropy_counter;

/* Emulated flash: word 0 holds the format magic, the regions follow. */
static uint8_t *flash_base(void)
{
    return port->nvm + 16;
}

/* The station's UART, polled: the bytes are out when link_tx returns. */
static void uart_tx(void *ctx, const uint8_t *data, size_t len)
{
    (void)ctx;
    port->link_tx(data, len);
    imucal_uart_link_tx_done(&link);
}

static int hal_flash_read(void *ctx, uint32_t addr, uint8_t *buf, size_t len)
{
    (void)ctx;
    if (port->flash)
        return port->flash->nvm_read(port->flash->ctx, addr, buf, len);
    memcpy(buf, flash_base() + addr, len);
    return IMUCAL_OK;
}

static int hal_flash_erase(void *ctx, uint32_t addr, size_t len)
{
    (void)ctx;
    if (port->flash)
        return port->flash->nvm_erase(port->flash->ctx, addr, len);
    memset(flash_base() + addr, 0xFF, len);
    return IMUCAL_OK;
}

static int hal_flash_program(void *ctx, uint32_t addr, const uint8_t *data, size_t len)
{
    uint8_t *p = flash_base() + addr;
    size_t i;
    (void)ctx;
    if (port->flash)
        return port->flash->nvm_program(port->flash->ctx, addr, data, len);
    for (i = 0; i < len; i++)
        p[i] &= data[i]; /* NOR flash: bits only go 1 -> 0 */
    return IMUCAL_OK;
}

static uint64_t hal_now(void *ctx)
{
    (void)ctx;
    return port->clock_us();
}

static void feed_put(void *ctx, const uint8_t *data, size_t len)
{
    (void)ctx;
    port->feed_tx(data, len);
}

/* FEED_USED: which reading this read returned (see the header comment). */
static void feed_report_used(void)
{
    uint8_t p[8];
    p[0] = FEED_USED;
    imucal_put_u32(p + 1, last_no);
    imucal_put_u16(p + 5, board.seq);
    p[7] = board.streaming ? 1u : 0u;
    (void)imucal_frame_write(p, sizeof p, feed_put, NULL);
}

static int hal_sensor_read(void *ctx, uint64_t t_us, imucal_reading_t *out)
{
    (void)ctx;
    (void)t_us;
    if (fifo_len) {
        last = fifo[fifo_head];
        last_no = fifo_no[fifo_head];
        have_last = 1;
        fifo_head = (fifo_head + 1u) % FEED_FIFO;
        fifo_len--;
    }
    if (feed_report)
        feed_report_used();
    if (!have_last)
        return IMUCAL_EAGAIN;
    *out = last;
    return IMUCAL_OK;
}

static void hal_reset(void *ctx, imucal_reset_kind_t kind)
{
    (void)ctx;
    (void)kind;
    port->restart();
}

/* QEMU models no TRNG on these boards: seeds come from SHA-256 over a fast
 * counter at each request and a counter. Good enough for an emulator; a
 * real port feeds its TRNG here (the F405 has one: RNG at 0x50060800). */
static void hal_random(void *ctx, uint8_t *buf, size_t len)
{
    uint8_t digest[32];
    imucal_sha256_t h;
    uint64_t t = port->clock_ticks();
    (void)ctx;
    while (len > 0) {
        size_t n = len < 32u ? len : 32u;
        entropy_counter++;
        imucal_sha256_init(&h);
        imucal_sha256_update(&h, (const uint8_t *)&t, sizeof t);
        imucal_sha256_update(&h, (const uint8_t *)&entropy_counter, sizeof entropy_counter);
        imucal_sha256_update(&h, board.uds.seed, sizeof board.uds.seed);
        imucal_sha256_final(&h, digest);
        memcpy(buf, digest, n);
        buf += n;
        len -= n;
    }
}

static const imucal_hal_t hal = {
    hal_flash_read, hal_flash_erase, hal_flash_program,
    hal_now, hal_sensor_read, hal_reset, hal_random, NULL, NULL, /* ctx, kick: no watchdog */
};

static const imucal_nvm_layout_t layout = {
    /* RAM: 4-byte units, one erase per region, no erase time */
    {0u, SLOT_REGION}, SLOT_REGION, 2u * SLOT_REGION, COUNTER_LEN, 0u, 4u, 0u, 0u,
};

static void format_flash_once(void)
{
    uint32_t magic;
    memcpy(&magic, port->nvm, 4);
    if (magic != FLASH_MAGIC) { /* a factory-fresh part: everything erased */
        memset(flash_base(), 0xFF, 2u * SLOT_REGION + COUNTER_LEN);
        magic = FLASH_MAGIC;
        memcpy(port->nvm, &magic, 4);
    }
}

/* A NUL-terminated name into a fixed, zero-padded field (no strlen: newlib's is 220 B). */
static void put_name(uint8_t *dst, size_t cap, const char *src)
{
    size_t i;
    memset(dst, 0, cap);
    for (i = 0; i < cap && src[i] != '\0'; i++)
        dst[i] = (uint8_t)src[i];
}

static void provision(void)
{
    static const uint8_t default_uid[12] = {0x51, 0x45, 0x4D, 0x55, 0x00, 0x01,
                                            0x02, 0x03, 0x04, 0x05, 0x06, 0x07};
    const uint8_t *prov = port->prov;
    memcpy(cfg.uid, default_uid, 12);
    put_name(cfg.serial, sizeof cfg.serial, port->serial);
    if (memcmp(prov, "IMUP", 4) == 0) {
        memcpy(cfg.uid, prov + 4, 12);
        memcpy(cfg.serial, prov + 16, 16);
        cfg.node_id = (uint16_t)(prov[32] | (prov[33] << 8));
        clock_speed = (uint64_t)(prov[34] | (prov[35] << 8));
        if (clock_speed == 0u)
            clock_speed = 1u;
    }
    cfg.hw_version = 0x0100;
    cfg.fw_version[0] = 1;
    cfg.fw_version[1] = 0;
    cfg.fw_version[2] = 0;
    cfg.gyro_lsb = 1.0 / 131.0;
    cfg.accel_lsb = 1.0 / 16384.0;
    cfg.temp_lsb = 0.01;
    cfg.max_rate = IMUCAL_RATE_MAX;
    cfg.product_id = 1;
    put_name(cfg.model, sizeof cfg.model, port->model);
    cfg.secret = demo_secret;
    cfg.secret_len = sizeof demo_secret;
}

void qemu_board_feed_byte(uint8_t b)
{
    size_t n;
    const uint8_t *p;
    if (imucal_rx_byte(&feed_rx, b) != IMUCAL_RX_FRAME)
        return;
    p = imucal_rx_payload(&feed_rx, &n);
    if ((n != 16u && n != 20u) || p[0] != FEED_TYPE) {
        feed_ignored++;
        return;
    }
    if (fifo_len == FEED_FIFO) { /* full: drop the oldest */
        fifo_head = (fifo_head + 1u) % FEED_FIFO;
        fifo_len--;
    }
    {
        imucal_reading_t *r = &fifo[(fifo_head + fifo_len) % FEED_FIFO];
        unsigned i;
        r->temp = (int16_t)(p[1] | (p[2] << 8));
        for (i = 0; i < 3u; i++) {
            r->gyro[i] = (int16_t)(p[3 + 2 * i] | (p[4 + 2 * i] << 8));
            r->accel[i] = (int16_t)(p[9 + 2 * i] | (p[10 + 2 * i] << 8));
        }
        r->flags = p[15];
        fifo_no[(fifo_head + fifo_len) % FEED_FIFO] = n == 20u ? imucal_get_u32(p + 16) : NO_READING;
        if (n == 20u)
            feed_report = 1;
        fifo_len++;
    }
}

int qemu_board_init(const qemu_port_t *p)
{
    uint64_t now;
    int rc;
    port = p;
    if (!port->flash)
        format_flash_once();
    provision();
    imucal_rx_init(&feed_rx);
    rc = imucal_uart_link_init(&link, &cfg, link_queue, sizeof link_queue, uart_tx, NULL);
    if (rc != IMUCAL_OK)
        return rc;
    imucal_uart_link_bind(&link, &board);
    now = port->clock_us();
    return imucal_board_init(&board, &cfg, &hal, port->flash ? port->flash->layout : &layout,
                             (imucal_retained_t *)port->retained,
                             now, now * clock_speed);
}

void qemu_board_link_rx(const uint8_t *data, size_t len)
{
    uint64_t now = port->clock_us();
    imucal_uart_link_rx(&link, data, len, now, now * clock_speed);
}

int qemu_board_poll(void)
{
    uint64_t now = port->clock_us();
    return imucal_board_poll(&board, now, now * clock_speed);
}
