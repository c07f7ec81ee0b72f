#include <stdlib.h>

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
}
