/* The board's link to the station: a small vtable the core sends through.
 *
 * Two implementations: UART framing (uart_link.h, SPEC §1 - §2) and CAN with
 * ISO-TP (can.h, SPEC §4); each init fills an imucal_link_t in the board's
 * configuration, and the core never sees which one it has. Received bytes or
 * frames go to the link, which hands whole UDS requests to
 * imucal_board_request.
 *
 *  send_uds     queue one UDS answer (resp is the core's buffer, free again
 *               on return: the link copies or encodes it). IMUCAL_OK, or a
 *               negative code when the link had no room (counted by the board
 *               as uds_refused; the host's timeout and retry recover it, §5.11).
 *  send_sample  queue one §3 sample: IMUCAL_OK, or IMUCAL_EAGAIN when the link
 *               had no room (a full CAN mailbox, a UART queue still sending):
 *               the sample is dropped, seq counts it and the next one sent
 *               carries OVERRUN (§5.6).
 *  busy         1 while output the link accepted has not finished leaving
 *               (queued, or owned by a DMA transfer); NULL: never busy. The
 *               board resets after ECUReset only once it reads 0, so the
 *               answer is out before the MCU restarts.
 */
#ifndef IMUCAL_LINK_H
#define IMUCAL_LINK_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define IMUCAL_SAMPLE_LEN 21u /* one §3 sample */

typedef struct {
    int (*send_uds)(void *ctx, const uint8_t *resp, size_t len);
    int (*send_sample)(void *ctx, const uint8_t sample[IMUCAL_SAMPLE_LEN]);
    int (*busy)(void *ctx);
    void *ctx;
} imucal_link_t;

#ifdef __cplusplus
}
#endif

#endif
