/* The UART link (uart_link.h) on the host port: a transmitter that owns its
 * bytes until completion (imucal_host_uart_dma), the queue's refusals and
 * reserve, the ECUReset that waits for its answer, a transfer split at the
 * queue's end, and the init checks. */
#include "imucal/framing.h"
#include "imucal/status.h"
#include "imucal/uart_link.h"
#include "imucal_host.h"
#include "runner.h"
#include "test_host.h"

static imucal_host_t host;
static uint64_t now;

static void setup(int dma)
{
    now = 1000000;
    CHECK(test_host_init(&host, "UID-UART-LNK", "SN-UART", 0, NULL, NULL, now) == 0);
    imucal_host_uart_dma(&host, dma);
}

/* A UDS request from the station, framed. */
static void request(const uint8_t *req, size_t len)
{
    uint8_t payload[64], frame[80];
    int n;
    payload[0] = IMUCAL_PT_UDS;
    memcpy(payload + 1, req, len);
    n = imucal_frame_encode(payload, len + 1u, frame, sizeof frame);
    CHECK(n > 0);
    imucal_host_rx(&host, frame, (size_t)n, now, now);
}

/* The frame the link must send for type || data (UDS and NAK: a second 0x00). */
static size_t expected(uint8_t type, const uint8_t *data, size_t len, uint8_t *out, size_t cap)
{
    uint8_t payload[1100];
    int n;
    payload[0] = type;
    memcpy(payload + 1, data, len);
    n = imucal_frame_encode(payload, len + 1u, out, cap);
    CHECK(n > 0 && (size_t)n < cap);
    if (type != IMUCAL_PT_SAMPLE)
        out[n++] = 0x00;
    return (size_t)n;
}

/* Everything sent so far, decoded: payloads one after another into pays. */
typedef struct {
    uint8_t p[128][32];
    size_t len[128];
    size_t n;
} payloads_t;

static void decode_output(payloads_t *out)
{
    static uint8_t bytes[512];
    static imucal_rx_t rx;
    uint32_t got, i;
    imucal_rx_init(&rx);
    out->n = 0;
    while ((got = imucal_host_take(&host, bytes, sizeof bytes)) > 0)
        for (i = 0; i < got; i++)
            if (imucal_rx_byte(&rx, bytes[i]) == IMUCAL_RX_FRAME && out->n < 128u) {
                size_t n;
                const uint8_t *p = imucal_rx_payload(&rx, &n);
                out->len[out->n] = n;
                memcpy(out->p[out->n], p, n < 32u ? n : 32u);
                out->n++;
            }
    CHECK_EQ_U(rx.stats.crc + rx.stats.cobs + rx.stats.short_ + rx.stats.oversize, 0);
}

/* Free bytes in the UART link's queue. */
static uint32_t room(void)
{
    return host.uart.cap - 1u - (host.uart.head + host.uart.cap - host.uart.tail) % host.uart.cap;
}

static void complete_all(void)
{
    while (imucal_host_uart_complete(&host) > 0) {
    }
}

/* A transfer owns its bytes: later frames queue behind it and leave them
 * alone; tx is not called again before the completion. */
static void test_dma_owns_the_bytes_until_done(void)
{
    static const uint8_t tp[2] = {0x3E, 0x00}, ans[2] = {0x7E, 0x00};
    uint8_t want[16], snap[16], out[64];
    size_t nw = expected(IMUCAL_PT_UDS, ans, 2, want, sizeof want);
    const uint8_t *owned;
    setup(1);
    request(tp, 2);
    owned = host.dma_data;
    CHECK(owned != NULL);
    CHECK(owned >= host.uart_queue && owned + host.dma_len <= host.uart_queue + sizeof host.uart_queue);
    CHECK_EQ_U(host.dma_len, nw);
    CHECK_MEM(owned, want, nw);
    memcpy(snap, owned, nw);
    request(tp, 2); /* a second answer while the first is in flight */
    request(tp, 2);
    CHECK_EQ_U(host.uart.stats.transfers, 1);
    CHECK(host.dma_data == owned);
    CHECK_MEM(owned, snap, nw); /* untouched */
    CHECK_EQ_U(imucal_host_pending_output(&host), 0);
    CHECK(imucal_uart_link_busy(&host.uart));
    CHECK_EQ_U(imucal_host_uart_complete(&host), nw);
    CHECK_EQ_U(host.uart.stats.transfers, 2); /* the two queued answers: one run */
    CHECK_EQ_U(imucal_host_uart_complete(&host), 2u * nw);
    CHECK(!imucal_uart_link_busy(&host.uart));
    CHECK_EQ_U(imucal_host_uart_complete(&host), 0);
    CHECK_EQ_U(imucal_host_take(&host, out, sizeof out), 3u * nw);
    CHECK_MEM(out, want, nw);
    CHECK_MEM(out + nw, want, nw);
    CHECK_MEM(out + 2u * nw, want, nw);
    CHECK_EQ_U(host.board.counters.uds_refused, 0);
}

/* While a transfer is stuck, samples fill the queue only down to the
 * reserve: the rest are refused and counted, the next sample carries
 * OVERRUN and the seq jump (§5.6), NAKs keep the reserve too, and an answer
 * still fits. */
static void test_full_queue_refuses_samples_keeps_the_answer(void)
{
    static const uint8_t start[6] = {0x31, 0x01, 0x02, 0x00, 0xE8, 0x03}; /* 1 kHz */
    static const uint8_t ident[3] = {0x22, 0xF1, 0x80};
    static const uint8_t garbage[4] = {0x03, 0x01, 0x3E, 0x00}; /* too short for a CRC */
    static payloads_t got;
    uint32_t queued, i, refused, naks;
    setup(1);
    request(start, sizeof start);
    CHECK(host.board.streaming);
    imucal_host_poll(&host, now, now + 99000); /* samples 0 .. 99 due */
    queued = host.board.counters.samples - host.board.counters.samples_dropped;
    refused = host.uart.stats.samples_refused;
    CHECK_EQ_U(host.board.counters.samples, 100);
    CHECK(refused > 0);
    CHECK_EQ_U(host.board.counters.samples_dropped, refused);
    CHECK_EQ_U(queued + refused, 100);
    /* what is left, with the start's answer still in flight (its bytes are
     * the next answer's once it has left), is the reserve and less than one
     * more sample */
    {
        static const uint8_t ans[4] = {0x71, 0x01, 0x02, 0x00};
        uint8_t f[16];
        size_t a = expected(IMUCAL_PT_UDS, ans, sizeof ans, f, sizeof f);
        CHECK_EQ_U(host.dma_len, a);
        CHECK(room() + a >= IMUCAL_UART_LINK_RESERVE);
        CHECK(room() + a < IMUCAL_UART_LINK_RESERVE + IMUCAL_UART_SAMPLE_FRAME);
    }
    naks = host.uart.stats.naks;
    for (i = 0; i < 4u; i++) /* 4 NAKs of 7 bytes: at most 3 fit beside the reserve */
        imucal_host_rx(&host, garbage, sizeof garbage, now, now + 99000);
    naks = host.uart.stats.naks - naks;
    CHECK(host.uart.stats.naks_refused >= 1u);
    CHECK_EQ_U(naks + host.uart.stats.naks_refused, 4);
    request(ident, sizeof ident);
    CHECK_EQ_U(host.board.counters.uds_refused, 0);
    CHECK_EQ_U(host.uart.stats.uds_refused, 0);
    complete_all();
    imucal_host_poll(&host, now, now + 100000); /* sample 100 */
    complete_all();
    decode_output(&got);
    CHECK_EQ_U(got.n, 1u + queued + naks + 1u + 1u);
    CHECK(got.p[0][0] == IMUCAL_PT_UDS && got.p[0][1] == 0x71);
    for (i = 0; i < queued; i++) {
        const uint8_t *p = got.p[1 + i];
        CHECK(got.len[1 + i] == 22u && p[0] == IMUCAL_PT_SAMPLE);
        CHECK_EQ_U(p[1] | (p[2] << 8), i); /* seq 0 .. queued - 1 */
        CHECK(!(p[21] & IMUCAL_ST_OVERRUN));
    }
    for (i = 0; i < naks; i++)
        CHECK(got.p[1 + queued + i][0] == IMUCAL_PT_LINK_NAK &&
              got.p[1 + queued + i][1] == IMUCAL_NAK_SHORT);
    i = 1u + queued + naks;
    CHECK(got.p[i][0] == IMUCAL_PT_UDS && got.p[i][1] == 0x62);
    {
        const uint8_t *p = got.p[i + 1u];
        CHECK(p[0] == IMUCAL_PT_SAMPLE);
        CHECK_EQ_U(p[1] | (p[2] << 8), 100); /* seq counted the refused ones */
        CHECK(p[21] & IMUCAL_ST_OVERRUN);
    }
}

/* A long answer in flight counts toward the reserve: the stream goes on
 * beside it (38 samples in 2 KiB, as without it), and once it has left the
 * longest answer fits again. */
static void test_answer_in_flight_counts_toward_the_reserve(void)
{
    static const uint8_t start[6] = {0x31, 0x01, 0x02, 0x00, 0xE8, 0x03}; /* 1 kHz */
    static const uint8_t slot_a[3] = {0x22, 0xF1, 0xA1};                /* 651-byte answer */
    uint32_t queued;
    size_t a;
    setup(1);
    request(start, sizeof start);
    complete_all();
    request(slot_a, sizeof slot_a);
    a = host.dma_len;
    CHECK(a > 650u);
    imucal_host_poll(&host, now, now + 59000); /* samples 0 .. 59 due */
    queued = host.board.counters.samples - host.board.counters.samples_dropped;
    CHECK_EQ_U(queued, (IMUCAL_HOST_UART_QUEUE - 1u -
                        IMUCAL_UART_LINK_RESERVE) / IMUCAL_UART_SAMPLE_FRAME);
    CHECK(room() + a >= IMUCAL_UART_LINK_RESERVE);
    CHECK_EQ_U(imucal_host_uart_complete(&host), a); /* the answer has left */
    CHECK(room() >= IMUCAL_UART_LINK_RESERVE);      /* room for the longest answer */
    complete_all();
}

/* The ECUReset answer leaves before the MCU restarts: the board waits while
 * a transfer owns it and sends no samples meanwhile; with port_resets,
 * reset_due reads 1 only once it has left. */
static void test_reset_waits_for_the_answer(void)
{
    static const uint8_t reset[2] = {0x11, 0x01}, ans[2] = {0x51, 0x01};
    static const uint8_t start[4] = {0x31, 0x01, 0x02, 0x00};
    uint8_t want[16], out[256];
    size_t nw = expected(IMUCAL_PT_UDS, ans, 2, want, sizeof want), n;
    uint32_t boots, samples;
    setup(1);
    request(start, sizeof start);
    complete_all();
    (void)imucal_host_take(&host, out, sizeof out);
    boots = host.board.counters.boots;
    request(reset, 2);
    CHECK_EQ_U(host.resets, 0);
    CHECK_EQ_U(host.board.counters.boots, boots);
    samples = host.board.counters.samples;
    imucal_host_poll(&host, now + 5000, now + 50000); /* samples due, the answer in flight */
    CHECK_EQ_U(host.resets, 0);
    CHECK_EQ_U(host.board.counters.samples, samples);
    CHECK_EQ_U(imucal_host_uart_complete(&host), nw);
    CHECK_EQ_U(host.resets, 0); /* the completion only releases the bytes */
    imucal_host_poll(&host, now + 6000, now + 60000);
    CHECK_EQ_U(host.resets, 1);
    CHECK_EQ_U(host.board.counters.boots, boots + 1u);
    CHECK(!host.board.streaming);
    n = imucal_host_take(&host, out, sizeof out);
    CHECK_EQ_U(n, nw);
    CHECK_MEM(out, want, nw);

    setup(1);
    host.cfg.port_resets = 1;
    request(reset, 2);
    CHECK(!imucal_board_reset_due(&host.board));
    imucal_host_poll(&host, now, now);
    CHECK(!imucal_board_reset_due(&host.board));
    CHECK_EQ_U(imucal_host_uart_complete(&host), nw);
    CHECK(imucal_board_reset_due(&host.board));
    CHECK_EQ_U(host.resets, 0);
    imucal_board_reset(&host.board, now);
    CHECK_EQ_U(host.resets, 1);
}

/* A frame that crosses the end of the queue goes out as two transfers;
 * the byte stream is the frames, in order. */
static void test_wrap_splits_a_transfer(void)
{
    static const uint8_t ident[3] = {0x22, 0xF1, 0x80};
    static uint8_t out[4096], one[128];
    size_t n1 = 0, i, got;
    setup(0);
    for (i = 0; i < 40u; i++)
        request(ident, sizeof ident);
    got = imucal_host_take(&host, out, sizeof out);
    for (n1 = 1; n1 < got && !(out[n1 - 1] == 0 && out[n1] == 0); n1++) {
    }
    n1++; /* one answer frame with its second delimiter */
    memcpy(one, out, n1);
    CHECK_EQ_U(got, 40u * n1);
    for (i = 0; i < 40u; i++)
        CHECK_MEM(out + i * n1, one, n1);
    /* 40 frames through a 2,048-byte queue wrap at least once; each wrap
     * that falls inside a frame costs one more transfer */
    CHECK(40u * n1 > IMUCAL_HOST_UART_QUEUE);
    CHECK(host.uart.stats.transfers > 40u);
    CHECK(host.uart.stats.transfers <= 40u + (40u * n1) / IMUCAL_HOST_UART_QUEUE + 1u);
}

static void tx_nop(void *ctx, const uint8_t *data, size_t len)
{
    (void)ctx;
    (void)data;
    (void)len;
}

static void test_init_checks(void)
{
    static imucal_uart_link_t l;
    static uint8_t q[IMUCAL_UART_LINK_MIN_BUF];
    imucal_board_config_t cfg;
    memset(&cfg, 0, sizeof cfg);
    CHECK_EQ_U(imucal_uart_link_init(&l, &cfg, q, sizeof q - 1u, tx_nop, NULL), IMUCAL_EINVAL);
    CHECK_EQ_U(imucal_uart_link_init(&l, &cfg, q, sizeof q, NULL, NULL), IMUCAL_EINVAL);
    CHECK(cfg.link.send_uds == NULL);
    CHECK_EQ_U(imucal_uart_link_init(&l, &cfg, q, sizeof q, tx_nop, NULL), IMUCAL_OK);
    CHECK(cfg.link.send_uds != NULL && cfg.link.ctx == &l);
    CHECK_EQ_U(cfg.sample_bits, IMUCAL_UART_SAMPLE_BITS);
    /* a board without a link is refused */
    setup(0);
    memset(&host.cfg.link, 0, sizeof host.cfg.link);
    CHECK_EQ_U(imucal_board_init(&host.board, &host.cfg, &host.hal, &host.layout,
                                 &host.retained, now, now),
               IMUCAL_EINVAL);
}

void register_uart_link(void)
{
    test_register("uart_link/dma_owns_the_bytes_until_done", test_dma_owns_the_bytes_until_done);
    test_register("uart_link/full_queue_refuses_samples_keeps_the_answer",
                  test_full_queue_refuses_samples_keeps_the_answer);
    test_register("uart_link/answer_in_flight_counts_toward_the_reserve",
                  test_answer_in_flight_counts_toward_the_reserve);
    test_register("uart_link/reset_waits_for_the_answer", test_reset_waits_for_the_answer);
    test_register("uart_link/wrap_splits_a_transfer", test_wrap_splits_a_transfer);
    test_register("uart_link/init_checks", test_init_checks);
}
