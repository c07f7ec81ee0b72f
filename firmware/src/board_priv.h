/* What the board's source files share (board.c, board_dids.c, board_mem.c,
 * board_stream.c, board_field.c); not part of the public API: a port
 * includes imucal/board.h only. The imucal_bd_ names have external linkage
 * so the files can call each other; nothing outside the board calls them.
 */
#ifndef IMUCAL_BOARD_PRIV_H
#define IMUCAL_BOARD_PRIV_H

#include <stddef.h>
#include <stdint.h>

#include "imucal/board.h"
#include "imucal/status.h"

/* Handlers may read a slot into the response buffer past this offset, as
 * scratch (the answer's own bytes come before it). */
#define IMUCAL_BD_SCRATCH_OFF 16u

/* What the board does once the current request is answered. */
enum { IMUCAL_BD_RESET_NONE = 0, IMUCAL_BD_RESET_REQUESTED = 1, IMUCAL_BD_RESET_POWER = 2 };

static inline uint8_t *imucal_bd_scratch(imucal_board_t *b)
{
    return b->tx + IMUCAL_BD_SCRATCH_OFF;
}

static inline void imucal_bd_kick(const imucal_board_t *b)
{
    if (b->hal->kick)
        b->hal->kick(b->hal->ctx);
}

/* The sample clock never runs back. */
static inline void imucal_bd_advance(imucal_board_t *b, uint64_t sample_us)
{
    if (sample_us > b->sample_now_us)
        b->sample_now_us = sample_us;
}

/* A slot read that gave its bytes: a torn unit (ECC) reads as 0x00 and the
 * slot is invalid, but the host sees what is there (§5.5). */
static inline int imucal_bd_readable(int rc)
{
    return rc == IMUCAL_OK || rc == IMUCAL_EECC;
}

/* board.c: boot, resets, the serial link. */
/* §7.4 on the slots as they are in flash now (reads each into scratch). */
uint8_t imucal_bd_newest_slot(imucal_board_t *b, int valid[2], uint32_t seq[2]);
void imucal_bd_est_config(const imucal_nvm_header_t *h, imucal_est_config_t *cfg);
/* Run the (valid) record rec of slot: its calibration compensates from now.
 * Fits through b->fit_state: not reentrant. */
void imucal_bd_run_record(imucal_board_t *b, uint8_t slot, const uint8_t *rec);
/* The pending reset, unless the port resets itself (cfg->port_resets). */
void imucal_bd_do_reset(imucal_board_t *b, uint64_t now_us);
/* One framed payload on the UART (frame_start: byte before data, or NULL). */
void imucal_bd_send_payload(imucal_board_t *b, uint8_t type, const uint8_t *data, size_t len,
                            uint8_t *frame_start);

/* board_dids.c */
void imucal_bd_dids_install(imucal_uds_config_t *cfg);
/* §5.4 step 1: check data and stage it; 0 or an NRC. */
int imucal_bd_stage_record(imucal_board_t *b, const uint8_t *data, size_t len);
/* FIELD_STATE (§8.7) into out; 0 or an NRC. */
int imucal_bd_field_state(imucal_board_t *b, uint8_t out[IMUCAL_FIELD_STATE_LEN]);

/* board_mem.c: the routine table and the memory services. */
void imucal_bd_routines_install(imucal_uds_config_t *cfg);

/* board_stream.c */
int imucal_bd_rt_stream(void *app, imucal_uds_t *s, uint8_t type, const uint8_t *req, size_t len,
                        uint64_t now, imucal_resp_t *r);
/* The reading for the sample due at t (pulled, or pushed: cfg->push_readings). */
int imucal_bd_read_sensor(imucal_board_t *b, uint64_t t, uint64_t hal_t, imucal_reading_t *out);

/* board_field.c */
/* §8.7 at boot: the RAM state of the running record rec (NULL: none). */
void imucal_bd_field_boot(imucal_board_t *b, const uint8_t *rec);

#endif
