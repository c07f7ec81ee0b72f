/* The board's UART link (imucal/uart_link.h): receiver, LINK_NAKs and the
 * transmit queue a DMA transfer can own. */
#include "imucal/uart_link.h"

#include <string.h>

#include "imucal/ring.h" /* IMUCAL_RING_BARRIER */
#include "imucal/status.h"

/* Bytes from queue position t forward to pos. */
static uint32_t ahead(const imucal_uart_link_t *l, uint32_t t, uint32_t pos)
{
    return pos >= t ? pos - t : l->cap - t + pos;
}

/* Encode into the queue at l->write (room was checked: the frame fits). */
static void queue_put(void *ctx, const uint8_t *data, size_t len)
{
    imucal_uart_link_t *l = (imucal_uart_link_t *)ctx;
    uint8_t *buf = l->buf;
    uint32_t w = l->write, cap = l->cap;
    /* runs are short (COBS code bytes, data between zeros): a byte loop
     * beats a memcpy call */
    while (len-- > 0) {
        buf[w] = *data++;
        if (++w == cap)
            w = 0;
    }
    l->write = w;
}

/* Hand the queued bytes to the port, one contiguous run at a time, while no
 * transfer is in flight (a polled port completes each inside tx). */
static void pump(imucal_uart_link_t *l)
{
    while (l->in_flight == 0) {
        uint32_t t = l->tail, n;
        if (t == l->head)
            return;
        n = (l->head > t ? l->head : l->cap) - t;
        l->in_flight = n;
        l->stats.transfers++;
        l->tx(l->ctx, l->buf + t, n);
    }
}

/* One frame of type || data, if it fits. An answer may take any free byte;
 * a sample or a LINK_NAK must leave the reserve free, less what the last
 * answer still holds in the queue: the host asks again only once it has that
 * answer, and then its bytes are free for the next one. */
static int enqueue(imucal_uart_link_t *l, uint8_t type, const uint8_t *data, size_t len)
{
    static const uint8_t delimiter = 0x00;
    /* v1.1 (§1): a UDS message or LINK_NAK is followed by a second 0x00, so a
     * damaged delimiter still ends its frame; samples are not. */
    size_t extra = type == IMUCAL_PT_SAMPLE ? 0u : 1u;
    uint32_t t = l->tail; /* the ISR's side, read once */
    uint32_t q = ahead(l, t, l->head), keep = 0, at = l->head;
    if (len + 1u > IMUCAL_MAX_PAYLOAD)
        return IMUCAL_EINVAL;
    if (type != IMUCAL_PT_UDS) {
        uint32_t d = ahead(l, t, l->uds_end); /* up to the last answer's end */
        if (d == 0 || d > q)
            l->uds_len = 0; /* it has left */
        keep = IMUCAL_UART_LINK_RESERVE - (d < l->uds_len ? d : l->uds_len);
    }
    if ((size_t)(l->cap - 1u - q) < imucal_frame_max_len(len + 1u) + extra + keep)
        return IMUCAL_ENOSPC;
    l->write = at;
    (void)imucal_frame_write_typed(type, data, len, queue_put, l);
    if (extra)
        queue_put(l, &delimiter, 1);
    l->head = l->write;
    if (type == IMUCAL_PT_UDS) {
        l->uds_end = l->head;
        l->uds_len = ahead(l, at, l->head);
    }
    pump(l);
    return IMUCAL_OK;
}

static void send_nak(imucal_uart_link_t *l, uint8_t reason)
{
    if (enqueue(l, IMUCAL_PT_LINK_NAK, &reason, 1) == IMUCAL_OK)
        l->stats.naks++;
    else
        l->stats.naks_refused++;
}

static int uart_uds(void *ctx, const uint8_t *resp, size_t len)
{
    imucal_uart_link_t *l = (imucal_uart_link_t *)ctx;
    int rc = enqueue(l, IMUCAL_PT_UDS, resp, len);
    if (rc != IMUCAL_OK)
        l->stats.uds_refused++;
    return rc;
}

static int uart_sample(void *ctx, const uint8_t sample[IMUCAL_SAMPLE_LEN])
{
    imucal_uart_link_t *l = (imucal_uart_link_t *)ctx;
    if (enqueue(l, IMUCAL_PT_SAMPLE, sample, IMUCAL_SAMPLE_LEN) != IMUCAL_OK) {
        l->stats.samples_refused++;
        return IMUCAL_EAGAIN;
    }
    return IMUCAL_OK;
}

static int uart_busy(void *ctx)
{
    return imucal_uart_link_busy((const imucal_uart_link_t *)ctx);
}

static const imucal_link_t link_ops = {uart_uds, uart_sample, uart_busy, NULL};

int imucal_uart_link_init(imucal_uart_link_t *l, imucal_board_config_t *cfg, uint8_t *buf,
                          size_t cap, imucal_uart_tx_fn tx, void *ctx)
{
    if (l == NULL || cfg == NULL || buf == NULL || tx == NULL ||
        cap < IMUCAL_UART_LINK_MIN_BUF || cap > 0x7FFFFFFFu)
        return IMUCAL_EINVAL;
    memset(l, 0, sizeof *l);
    imucal_rx_init(&l->rx);
    l->buf = buf;
    l->cap = (uint32_t)cap;
    l->tx = tx;
    l->ctx = ctx;
    cfg->link = link_ops;
    cfg->link.ctx = l;
    cfg->sample_bits = IMUCAL_UART_SAMPLE_BITS;
    return IMUCAL_OK;
}

void imucal_uart_link_bind(imucal_uart_link_t *l, imucal_board_t *b)
{
    l->board = b;
}

void imucal_uart_link_tx_done(imucal_uart_link_t *l)
{
    uint32_t t = l->tail + l->in_flight;
    if (t >= l->cap)
        t -= l->cap;
    l->tail = t;
    IMUCAL_RING_BARRIER(); /* the bytes are released before the link may start again */
    l->in_flight = 0;
}

void imucal_uart_link_poll(imucal_uart_link_t *l)
{
    pump(l);
}

int imucal_uart_link_busy(const imucal_uart_link_t *l)
{
    return l->in_flight != 0 || l->tail != l->head;
}

/* The LINK_NAK reason of each receiver event that drops a frame, indexed by
 * imucal_rx_event_t (NONE, FRAME, OVERSIZE, COBS, SHORT, CRC). */
static const uint8_t nak_reason[] = {
    0, 0, IMUCAL_NAK_OVERSIZE, IMUCAL_NAK_COBS, IMUCAL_NAK_SHORT, IMUCAL_NAK_CRC};

void imucal_uart_link_rx(imucal_uart_link_t *l, const uint8_t *data, size_t len,
                         uint64_t now_us, uint64_t sample_us)
{
    size_t i;
    for (i = 0; i < len; i++) {
        size_t n;
        const uint8_t *p;
        imucal_rx_event_t ev = imucal_rx_byte(&l->rx, data[i]);
        if (ev == IMUCAL_RX_NONE)
            continue;
        if (ev != IMUCAL_RX_FRAME) {
            /* v1.1 §1 rule 7: every frame dropped by rules 2 - 5 gets a LINK_NAK */
            send_nak(l, nak_reason[ev]);
            continue;
        }
        p = imucal_rx_payload(&l->rx, &n);
        switch (imucal_payload_classify(p, n)) {
        case IMUCAL_PAYLOAD_UDS:
            if (l->board)
                imucal_board_request(l->board, p + 1, n - 1u, now_us, sample_us);
            break;
        case IMUCAL_PAYLOAD_SAMPLE:
        case IMUCAL_PAYLOAD_LINK_NAK:
            l->stats.host_samples++; /* well-formed, but not for a board: ignored */
            break;
        case IMUCAL_PAYLOAD_UNKNOWN_TYPE:
            l->stats.unknown_type++;
            send_nak(l, IMUCAL_NAK_PAYLOAD);
            break;
        default:
            l->stats.bad_length++;
            send_nak(l, IMUCAL_NAK_PAYLOAD);
            break;
        }
    }
}
