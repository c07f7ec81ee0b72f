#include "imucal/framing.h"

#include "imucal/crc.h"
#include "imucal/status.h"

void imucal_rx_init(imucal_rx_t *rx)
{
    rx->stats.frames = rx->stats.oversize = rx->stats.cobs = 0;
    rx->stats.short_ = rx->stats.crc = rx->stats.bytes_in = 0;
    imucal_rx_reset(rx);
}

static void rx_start_body(imucal_rx_t *rx)
{
    rx->body_len = 0;
    rx->out_len = 0;
    rx->remaining = 0;
    rx->code = 0;
    rx->decoded_over = 0;
    rx->crc = IMUCAL_CRC16_INIT;
}

void imucal_rx_reset(imucal_rx_t *rx)
{
    rx->skipping = 0;
    rx_start_body(rx);
}

static void rx_out(imucal_rx_t *rx, uint8_t b)
{
    rx->crc = imucal_crc16(rx->crc, &b, 1);
    if (rx->out_len < IMUCAL_RX_BUF)
        rx->buf[rx->out_len] = b;
    else
        rx->decoded_over = 1; /* cannot happen for bodies <= IMUCAL_MAX_BODY */
    rx->out_len++;
}

/* A delimiter ends the body: classify it in the reference order
 * (cobs, short, crc, oversize). */
static imucal_rx_event_t rx_end_body(imucal_rx_t *rx)
{
    imucal_rx_event_t ev;
    if (rx->body_len == 0)
        return IMUCAL_RX_NONE; /* an empty frame is not counted */
    if (rx->remaining != 0) { /* the last block is missing bytes */
        rx->stats.cobs++;
        ev = IMUCAL_RX_COBS;
    } else if (rx->out_len < 3u) {
        rx->stats.short_++;
        ev = IMUCAL_RX_SHORT;
    } else if (rx->crc != 0) {
        rx->stats.crc++;
        ev = IMUCAL_RX_CRC;
    } else if (rx->decoded_over || rx->out_len - 2u > IMUCAL_MAX_PAYLOAD) {
        rx->stats.oversize++;
        ev = IMUCAL_RX_OVERSIZE;
    } else {
        rx->stats.frames++;
        ev = IMUCAL_RX_FRAME;
    }
    return ev;
}

imucal_rx_event_t imucal_rx_byte(imucal_rx_t *rx, uint8_t byte)
{
    rx->stats.bytes_in++;
    if (rx->skipping) {
        if (byte == 0) {
            rx->skipping = 0;
            rx_start_body(rx);
        }
        return IMUCAL_RX_NONE;
    }
    if (byte == 0) {
        imucal_rx_event_t ev = rx_end_body(rx);
        uint16_t keep = rx->out_len;
        rx_start_body(rx);
        rx->out_len = ev == IMUCAL_RX_FRAME ? keep : 0; /* payload stays readable */
        return ev;
    }
    if (rx->body_len == 0)
        rx->out_len = 0;
    if (rx->body_len >= IMUCAL_MAX_BODY) {
        /* Rule 2: one oversize per run, then resynchronise at the next 0x00. */
        rx->stats.oversize++;
        rx->skipping = 1;
        rx_start_body(rx);
        return IMUCAL_RX_OVERSIZE;
    }
    rx->body_len++;
    if (rx->remaining == 0) {
        /* A code byte; the zero a previous short block stood for comes first. */
        if (rx->code != 0 && rx->code < 0xFFu)
            rx_out(rx, 0);
        rx->code = byte;
        rx->remaining = (uint16_t)(byte - 1u);
    } else {
        rx_out(rx, byte);
        rx->remaining--;
    }
    return IMUCAL_RX_NONE;
}

const uint8_t *imucal_rx_payload(const imucal_rx_t *rx, size_t *len)
{
    *len = rx->out_len >= 2u ? (size_t)rx->out_len - 2u : 0u;
    return rx->buf;
}

imucal_payload_kind_t imucal_payload_classify(const uint8_t *payload, size_t len)
{
    if (len == 0)
        return IMUCAL_PAYLOAD_BAD_LENGTH;
    if (payload[0] == IMUCAL_PT_SAMPLE)
        return len == 22u ? IMUCAL_PAYLOAD_SAMPLE : IMUCAL_PAYLOAD_BAD_LENGTH;
    if (payload[0] == IMUCAL_PT_UDS)
        return len >= 2u ? IMUCAL_PAYLOAD_UDS : IMUCAL_PAYLOAD_BAD_LENGTH;
    if (payload[0] == IMUCAL_PT_LINK_NAK)
        return len == IMUCAL_LINK_NAK_LEN ? IMUCAL_PAYLOAD_LINK_NAK : IMUCAL_PAYLOAD_BAD_LENGTH;
    return IMUCAL_PAYLOAD_UNKNOWN_TYPE;
}

size_t imucal_frame_max_len(size_t payload_len)
{
    size_t n = payload_len + 2u;
    size_t codes = (n + 253u) / 254u;
    return n + (codes ? codes : 1u) + 1u;
}

/* The body of one frame: type || data || CRC16_BE(type || data). */
typedef struct {
    const uint8_t *data;
    size_t len; /* of data; the body is len + 3 bytes */
    uint8_t type;
    uint8_t trailer[2];
} body_t;

static uint8_t body_at(const body_t *b, size_t i)
{
    if (i == 0)
        return b->type;
    return i <= b->len ? b->data[i - 1u] : b->trailer[i - 1u - b->len];
}

/* Bytes [start, end) of the body, in runs split where it crosses from the
 * type byte into data and from data into the trailer. */
static void put_run(const body_t *b, size_t start, size_t end, imucal_put_fn put, void *ctx)
{
    if (start == 0 && end > 0) {
        put(ctx, &b->type, 1);
        start = 1;
    }
    if (start < end && start <= b->len) {
        size_t stop = end < b->len + 1u ? end : b->len + 1u;
        put(ctx, b->data + (start - 1u), stop - start);
        start = stop;
    }
    if (start < end)
        put(ctx, b->trailer + (start - 1u - b->len), end - start);
}

/* The COBS encoder of the reference (Python `cobs`): a block ends at a zero
 * or after 254 data bytes; no code byte follows a 254-run that ends the data. */
int imucal_frame_write_typed(uint8_t type, const uint8_t *data, size_t len, imucal_put_fn put,
                             void *ctx)
{
    body_t b;
    uint16_t crc;
    size_t n, start;
    uint8_t code;
    if ((data == NULL && len > 0) || len + 1u > IMUCAL_MAX_PAYLOAD || put == NULL)
        return IMUCAL_EINVAL;
    b.type = type;
    b.data = data;
    b.len = len;
    crc = imucal_crc16(IMUCAL_CRC16_INIT, &type, 1);
    if (len)
        crc = imucal_crc16(crc, data, len);
    b.trailer[0] = (uint8_t)(crc >> 8);
    b.trailer[1] = (uint8_t)(crc & 0xFFu);
    n = len + 3u;
    start = 0;
    for (;;) {
        size_t end = start;
        int zero = 0;
        while (end < n && end - start < 254u) {
            if (body_at(&b, end) == 0) {
                zero = 1;
                break;
            }
            end++;
        }
        code = (uint8_t)(end - start + 1u);
        put(ctx, &code, 1);
        put_run(&b, start, end, put, ctx);
        if (zero) {
            start = end + 1u;
            if (start == n) { /* data ended with a zero: one more (empty) block */
                code = 1;
                put(ctx, &code, 1);
                break;
            }
        } else if (end == n) {
            break;
        } else {
            start = end; /* a full 254-byte block; the data goes on */
        }
    }
    code = 0;
    put(ctx, &code, 1);
    return IMUCAL_OK;
}

int imucal_frame_write(const uint8_t *payload, size_t len, imucal_put_fn put, void *ctx)
{
    if (payload == NULL || len == 0)
        return IMUCAL_EINVAL;
    return imucal_frame_write_typed(payload[0], payload + 1, len - 1u, put, ctx);
}

typedef struct {
    uint8_t *out;
    size_t cap;
    size_t len;
    int overflow;
} buf_sink_t;

static void buf_put(void *ctx, const uint8_t *data, size_t len)
{
    buf_sink_t *s = (buf_sink_t *)ctx;
    size_t i;
    for (i = 0; i < len; i++) {
        if (s->len < s->cap)
            s->out[s->len] = data[i];
        else
            s->overflow = 1;
        s->len++;
    }
}

int imucal_frame_encode(const uint8_t *payload, size_t len, uint8_t *out, size_t cap)
{
    buf_sink_t s;
    int rc;
    if (out == NULL)
        return IMUCAL_EINVAL;
    s.out = out;
    s.cap = cap;
    s.len = 0;
    s.overflow = 0;
    rc = imucal_frame_write(payload, len, buf_put, &s);
    if (rc != IMUCAL_OK)
        return rc;
    if (s.overflow)
        return IMUCAL_ENOSPC;
    return (int)s.len;
}
