#include <stdlib.h>

#include "imucal/crc.h"
#include "imucal/framing.h"
#include "imucal/status.h"
#include "runner.h"
#include "vectors.h"

static imucal_rx_t rx;

static void test_frame_vectors(void)
{
    const json_value *vs = json_get(vec_file("frames.json"), "vectors");
    size_t i;
    CHECK(vs && vs->length == 4);
    for (i = 0; vs && i < vs->length; i++) {
        size_t np, nf, k, got_n = 0;
        uint8_t *payload = vec_hex(&vs->items[i], "payload", &np);
        uint8_t *frame = vec_hex(&vs->items[i], "frame", &nf);
        uint8_t out[IMUCAL_MAX_FRAME];
        int frames = 0;
        int n = imucal_frame_encode(payload, np, out, sizeof out);
        CHECK_EQ_U(n, nf);
        CHECK_MEM(out, frame, nf);
        CHECK(imucal_frame_max_len(np) >= nf);
        /* and back, one byte at a time */
        imucal_rx_init(&rx);
        for (k = 0; k < nf; k++) {
            if (imucal_rx_byte(&rx, frame[k]) == IMUCAL_RX_FRAME) {
                const uint8_t *p = imucal_rx_payload(&rx, &got_n);
                frames++;
                CHECK_EQ_U(got_n, np);
                CHECK_MEM(p, payload, np);
            }
        }
        CHECK_EQ_U(frames, 1);
        CHECK_EQ_U(imucal_frame_encode(payload, np, out, nf - 1u), IMUCAL_ENOSPC);
        free(payload);
        free(frame);
    }
}

static void test_sample_frame_vector(void)
{
    const json_value *v = vec_named("samples.json", "V3");
    size_t np, nf;
    uint8_t *payload = vec_hex(v, "payload", &np);
    uint8_t *frame = vec_hex(v, "frame", &nf);
    uint8_t out[64];
    CHECK_EQ_U(imucal_frame_encode(payload, np, out, sizeof out), 26);
    CHECK_MEM(out, frame, nf);
    CHECK_EQ_U(imucal_payload_classify(payload, np), IMUCAL_PAYLOAD_SAMPLE);
    CHECK_EQ_U(imucal_payload_classify(payload, np - 1u), IMUCAL_PAYLOAD_BAD_LENGTH);
    free(payload);
    free(frame);
}

static const char *kind_name(imucal_rx_event_t e)
{
    switch (e) {
    case IMUCAL_RX_OVERSIZE: return "oversize";
    case IMUCAL_RX_COBS: return "cobs";
    case IMUCAL_RX_SHORT: return "short";
    case IMUCAL_RX_CRC: return "crc";
    case IMUCAL_RX_FRAME: return "frame";
    default: return "none";
    }
}

static void test_receiver_vectors(void)
{
    const json_value *vs = json_get(vec_file("receiver.json"), "vectors");
    size_t i;
    CHECK(vs && vs->length == 2);
    for (i = 0; vs && i < vs->length; i++) {
        const json_value *v = &vs->items[i];
        const json_value *events = json_get(v, "events");
        const json_value *c = json_get(v, "counters");
        size_t n, k, ev = 0;
        uint8_t *stream = vec_hex(v, "stream", &n);
        imucal_rx_init(&rx);
        for (k = 0; k < n; k++) {
            imucal_rx_event_t e = imucal_rx_byte(&rx, stream[k]);
            const json_value *want;
            if (e == IMUCAL_RX_NONE)
                continue;
            want = json_at(events, ev++);
            CHECK(want != NULL);
            if (!want)
                break;
            CHECK(!strcmp(json_get(want, "kind")->string, kind_name(e)));
            if (e == IMUCAL_RX_FRAME) {
                size_t pn, wn;
                const uint8_t *p = imucal_rx_payload(&rx, &pn);
                uint8_t *w = vec_hex(want, "payload", &wn);
                CHECK_EQ_U(pn, wn);
                CHECK_MEM(p, w, wn);
                free(w);
            }
        }
        CHECK_EQ_U(ev, events->length);
        CHECK_EQ_U(rx.stats.frames, vec_num_key(c, "frames"));
        CHECK_EQ_U(rx.stats.oversize, vec_num_key(c, "oversize"));
        CHECK_EQ_U(rx.stats.cobs, vec_num_key(c, "cobs"));
        CHECK_EQ_U(rx.stats.short_, vec_num_key(c, "short"));
        CHECK_EQ_U(rx.stats.crc, vec_num_key(c, "crc"));
        CHECK_EQ_U(rx.stats.bytes_in, n);
        free(stream);
    }
}

/* COBS as the reference (Python `cobs`) defines it, written out plainly: a
 * block ends at a zero or after 254 data bytes; no code byte follows a
 * 254-run that ends the data. */
static size_t cobs_ref(const uint8_t *in, size_t n, uint8_t *out)
{
    size_t o = 1, code_at = 0, i;
    uint8_t code = 1;
    for (i = 0; i < n; i++) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
            continue;
        }
        out[o++] = in[i];
        if (++code == 0xFF) {
            out[code_at] = code;
            code = 1;
            if (i + 1u < n)
                code_at = o++;
            else
                return o; /* the data ended with a full block */
        }
    }
    out[code_at] = code;
    return o;
}

typedef struct {
    uint8_t buf[IMUCAL_MAX_FRAME + 8u];
    size_t len;
} sink_t;

static void sink_put(void *ctx, const uint8_t *data, size_t len)
{
    sink_t *s = (sink_t *)ctx;
    memcpy(s->buf + s->len, data, len);
    s->len += len;
}

/* imucal_frame_write_typed (type byte, data elsewhere) equals COBS of
 * type || data || CRC around the 254-byte block edges, with zeros in the
 * type, the data and the CRC's place. */
static void test_typed_write_equals_reference(void)
{
    static uint8_t data[IMUCAL_MAX_PAYLOAD], body[IMUCAL_MAX_PAYLOAD + 2u];
    static uint8_t want[IMUCAL_MAX_FRAME + 8u];
    static sink_t got;
    static const size_t lens[] = {0, 1, 2, 250, 251, 252, 253, 254, 255, 507, 508, 509, 1023};
    size_t li, pat;
    for (pat = 0; pat < 4u; pat++)
        for (li = 0; li < sizeof lens / sizeof lens[0]; li++) {
            size_t len = lens[li], k, n;
            uint16_t crc;
            uint8_t type = pat == 3u ? 0x00 : 0x01;
            for (k = 0; k < len; k++)
                data[k] = pat == 1u && k % 97u == 5u ? 0u : (uint8_t)(k % 255u + 1u);
            if (pat == 2u && len)
                data[len - 1u] = 0; /* data ends with a zero */
            body[0] = type;
            memcpy(body + 1, data, len);
            crc = imucal_crc16(IMUCAL_CRC16_INIT, body, len + 1u);
            body[len + 1u] = (uint8_t)(crc >> 8);
            body[len + 2u] = (uint8_t)crc;
            n = cobs_ref(body, len + 3u, want);
            want[n++] = 0x00;
            got.len = 0;
            CHECK_EQ_U(imucal_frame_write_typed(type, data, len, sink_put, &got), IMUCAL_OK);
            CHECK_EQ_U(got.len, n);
            CHECK_MEM(got.buf, want, n);
            CHECK(imucal_frame_max_len(len + 1u) >= n);
        }
    CHECK_EQ_U(imucal_frame_write_typed(1, data, IMUCAL_MAX_PAYLOAD, sink_put, &got),
               IMUCAL_EINVAL);
    CHECK_EQ_U(imucal_frame_write_typed(1, NULL, 1, sink_put, &got), IMUCAL_EINVAL);
}

static void test_limits(void)
{
    /* the largest payload fits and comes back; one byte more is refused */
    static uint8_t payload[IMUCAL_MAX_PAYLOAD + 1u], out[IMUCAL_MAX_FRAME + 8u];
    size_t k, n;
    int len, frames = 0;
    for (k = 0; k < sizeof payload; k++)
        payload[k] = (uint8_t)(k * 7u);
    payload[0] = IMUCAL_PT_UDS;
    len = imucal_frame_encode(payload, IMUCAL_MAX_PAYLOAD, out, sizeof out);
    CHECK(len > 0 && (size_t)len <= IMUCAL_MAX_FRAME);
    CHECK_EQ_U(imucal_frame_encode(payload, IMUCAL_MAX_PAYLOAD + 1u, out, sizeof out), IMUCAL_EINVAL);
    CHECK_EQ_U(imucal_frame_encode(payload, 0, out, sizeof out), IMUCAL_EINVAL);
    imucal_rx_init(&rx);
    for (k = 0; k < (size_t)len; k++)
        frames += imucal_rx_byte(&rx, out[k]) == IMUCAL_RX_FRAME;
    CHECK_EQ_U(frames, 1);
    CHECK(imucal_rx_payload(&rx, &n) != NULL && n == IMUCAL_MAX_PAYLOAD);
    /* 1031 body bytes are accepted; the 1032nd makes one oversize run */
    imucal_rx_init(&rx);
    for (k = 0; k < IMUCAL_MAX_BODY; k++)
        CHECK_EQ_U(imucal_rx_byte(&rx, 0x01), IMUCAL_RX_NONE);
    CHECK_EQ_U(imucal_rx_byte(&rx, 0x01), IMUCAL_RX_OVERSIZE);
    for (k = 0; k < 5000; k++)
        CHECK_EQ_U(imucal_rx_byte(&rx, 0x02), IMUCAL_RX_NONE);
    CHECK_EQ_U(imucal_rx_byte(&rx, 0x00), IMUCAL_RX_NONE);
    CHECK_EQ_U(rx.stats.oversize, 1);
    /* a body that decodes to a payload over 1024 is oversize too (all-zero payload) */
    imucal_rx_init(&rx);
    for (k = 0; k < 1030; k++)
        imucal_rx_byte(&rx, 0x01);
    CHECK_EQ_U(imucal_rx_byte(&rx, 0x00), IMUCAL_RX_CRC); /* CRC of zeros is not zero */
    CHECK_EQ_U(imucal_payload_classify((const uint8_t *)"\x03", 1), IMUCAL_PAYLOAD_UNKNOWN_TYPE);
    CHECK_EQ_U(imucal_payload_classify((const uint8_t *)"\x01", 1), IMUCAL_PAYLOAD_BAD_LENGTH);
}

void register_framing(void)
{
    test_register("framing/frame_vectors", test_frame_vectors);
    test_register("framing/sample_frame_vector", test_sample_frame_vector);
    test_register("framing/receiver_vectors", test_receiver_vectors);
    test_register("framing/limits", test_limits);
    test_register("framing/typed_write_equals_reference", test_typed_write_equals_reference);
}
