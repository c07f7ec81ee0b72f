/* UART framing, SPEC §1 and §2: COBS(payload || CRC16_BE(payload)) || 0x00.
 *
 * The receiver takes one byte at a time and decodes COBS on the fly into
 * its own fixed buffer, so it never holds the encoded body: one buffer of
 * IMUCAL_RX_BUF bytes is all its RAM. The board's UART link (uart_link.h)
 * owns one and runs it in the main loop, not in an ISR. Errors are counted, never reported by stopping: the next good frame after
 * the next delimiter is delivered (§1 rule 6). Counters wrap at 2^32.
 */
#ifndef IMUCAL_FRAMING_H
#define IMUCAL_FRAMING_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define IMUCAL_MAX_PAYLOAD 1024u
/* 1024 payload + 2 CRC + ceil(1026/254) COBS code bytes + 1 delimiter. */
#define IMUCAL_MAX_FRAME 1032u
/* The longest body (frame without its delimiter) a receiver accepts. */
#define IMUCAL_MAX_BODY (IMUCAL_MAX_FRAME - 1u)
/* A body of IMUCAL_MAX_BODY bytes decodes to at most one byte less. */
#define IMUCAL_RX_BUF (IMUCAL_MAX_BODY - 1u)

/* Payload type bytes (§2). */
#define IMUCAL_PT_UDS 0x01u
#define IMUCAL_PT_SAMPLE 0x02u
#define IMUCAL_PT_SAMPLE_BATCH 0x03u /* reserved: a receiver counts it unknown_type */
#define IMUCAL_PT_LINK_NAK 0x04u     /* v1.1: 04 <reason>, board -> host (§1 rule 7) */
#define IMUCAL_LINK_NAK_LEN 2u

/* LINK_NAK reasons (§1 rule 7). */
#define IMUCAL_NAK_CRC 1u
#define IMUCAL_NAK_COBS 2u
#define IMUCAL_NAK_SHORT 3u
#define IMUCAL_NAK_OVERSIZE 4u
#define IMUCAL_NAK_PAYLOAD 5u /* unknown type or wrong length */

/* What imucal_rx_byte reports for the byte it was given. */
typedef enum {
    IMUCAL_RX_NONE = 0,     /* nothing completed (or an empty frame) */
    IMUCAL_RX_FRAME = 1,    /* a good payload: imucal_rx_payload() */
    IMUCAL_RX_OVERSIZE = 2, /* dropped and counted, per §1 */
    IMUCAL_RX_COBS = 3,
    IMUCAL_RX_SHORT = 4,
    IMUCAL_RX_CRC = 5
} imucal_rx_event_t;

typedef struct {
    uint32_t frames;
    uint32_t oversize;
    uint32_t cobs;
    uint32_t short_;
    uint32_t crc;
    uint32_t bytes_in;
} imucal_rx_stats_t;

typedef struct {
    imucal_rx_stats_t stats;
    uint16_t body_len;    /* encoded bytes of the current body */
    uint16_t out_len;     /* decoded bytes so far (payload + CRC) */
    uint16_t remaining;   /* data bytes left in the current COBS block */
    uint8_t code;         /* code byte of the current block; 0 before the first */
    uint8_t skipping;     /* discarding the rest of an oversize run */
    uint8_t decoded_over; /* decoded bytes did not fit (counted oversize) */
    uint16_t crc;         /* CRC-16 over every decoded byte: 0 at the end if good */
    uint8_t buf[IMUCAL_RX_BUF];
} imucal_rx_t;

void imucal_rx_init(imucal_rx_t *rx);
/* Forget a partial frame (e.g. after a reconnect); keep the counters. */
void imucal_rx_reset(imucal_rx_t *rx);
imucal_rx_event_t imucal_rx_byte(imucal_rx_t *rx, uint8_t byte);
/* The payload of the last IMUCAL_RX_FRAME; valid until the next byte. */
const uint8_t *imucal_rx_payload(const imucal_rx_t *rx, size_t *len);

/* §1 rule 5 / §2 classification of one good payload. */
typedef enum {
    IMUCAL_PAYLOAD_UDS = 0,
    IMUCAL_PAYLOAD_SAMPLE = 1,
    IMUCAL_PAYLOAD_UNKNOWN_TYPE = 2,
    IMUCAL_PAYLOAD_BAD_LENGTH = 3,
    IMUCAL_PAYLOAD_LINK_NAK = 4 /* v1.1: a well-formed LINK_NAK (a board ignores one) */
} imucal_payload_kind_t;

imucal_payload_kind_t imucal_payload_classify(const uint8_t *payload, size_t len);

/* Bytes on the wire for a payload of len bytes, delimiter included. */
size_t imucal_frame_max_len(size_t payload_len);

/* Encode one frame into out (capacity cap); returns the frame length or
 * IMUCAL_EINVAL (payload empty or over IMUCAL_MAX_PAYLOAD) / IMUCAL_ENOSPC. */
int imucal_frame_encode(const uint8_t *payload, size_t len, uint8_t *out, size_t cap);

/* The same frame, handed to put() in runs, with no buffer of its own (the
 * payload is read twice: COBS needs to look ahead to the next zero). */
typedef void (*imucal_put_fn)(void *ctx, const uint8_t *data, size_t len);
int imucal_frame_write(const uint8_t *payload, size_t len, imucal_put_fn put, void *ctx);
/* The same for the payload type || data (len bytes of data, 0 allowed), so a
 * sender need not copy its data behind the type byte (uart_link.h). */
int imucal_frame_write_typed(uint8_t type, const uint8_t *data, size_t len, imucal_put_fn put,
                             void *ctx);

#ifdef __cplusplus
}
#endif

#endif
