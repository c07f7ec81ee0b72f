/* The NVM record (layout 1, 648 bytes) and the A/B slots, SPEC §7.
 *
 * Records are handled as the raw bytes they are in flash; the few fields the
 * board needs are read out with imucal_nvm_header(). Validation follows the
 * reference's order (firmware_protocol/nvm.py) so that a reason can be
 * reported the same way: length, erased, magic, layout, record length, CRC,
 * uid, station_id, values.
 *
 * Flash layout: two slots and a small write counter, each in erase units of
 * their own (imucal_nvm_layout_t, chosen by the port). A commit increments
 * the counter, erases the target slot and programs the record in address
 * order with the CRC-32 (the last 4 bytes) last, so power lost at any byte
 * leaves a slot whose CRC cannot match: the other slot stays in force.
 */
#ifndef IMUCAL_NVM_H
#define IMUCAL_NVM_H

#include <stddef.h>
#include <stdint.h>

#include "imucal/hal.h"

#define IMUCAL_RECORD_SIZE 648u
#define IMUCAL_BODY_SIZE 644u /* bytes covered by the CRC-32 */
#define IMUCAL_UID_LEN 12u
#define IMUCAL_STATION_ID_LEN 16u
#define IMUCAL_LAYOUT_VERSION 1u
#define IMUCAL_GYRO_OFFSET 84u
#define IMUCAL_ACCEL_OFFSET 364u
#define IMUCAL_NO_SLOT 0xFFu

/* Why a slot is not valid (IMUCAL_NVM_VALID when it is). */
typedef enum {
    IMUCAL_NVM_VALID = 0,
    IMUCAL_NVM_BAD_LENGTH,
    IMUCAL_NVM_ERASED,
    IMUCAL_NVM_BAD_MAGIC,
    IMUCAL_NVM_BAD_LAYOUT,
    IMUCAL_NVM_BAD_CRC,
    IMUCAL_NVM_BAD_UID,
    IMUCAL_NVM_BAD_STATION_ID,
    IMUCAL_NVM_BAD_VALUES
} imucal_nvm_reason_t;

/* The header fields of §7.1 the board uses. */
typedef struct {
    uint32_t sequence;
    uint8_t model;
    uint8_t flags;
    float breakpoint, t_ref, min_dt, n_cap, decay, t_min, t_max, min_spread;
    uint64_t cal_time;
} imucal_nvm_header_t;

imucal_nvm_reason_t imucal_nvm_check(const uint8_t *data, size_t len,
                                     const uint8_t uid[IMUCAL_UID_LEN]);
/* Header fields of a record (no validation; call imucal_nvm_check first). */
void imucal_nvm_header(const uint8_t rec[IMUCAL_RECORD_SIZE], imucal_nvm_header_t *hdr);
/* Sensor 0 (gyro) or 1 (accel) state, 35 doubles. */
void imucal_nvm_state(const uint8_t rec[IMUCAL_RECORD_SIZE], unsigned sensor, double state[35]);
/* The stored sequence field (raw, valid or not). */
uint32_t imucal_nvm_stored_sequence(const uint8_t rec[IMUCAL_RECORD_SIZE]);
/* CRC-32 of the first 644 bytes (what VERIFY reports). */
uint32_t imucal_nvm_record_crc(const uint8_t rec[IMUCAL_RECORD_SIZE]);
/* Write the CRC-32 into bytes 644..647 of a record. */
void imucal_nvm_seal(uint8_t rec[IMUCAL_RECORD_SIZE]);

/* RFC 1982 serial comparison, 32 bits: a newer than b when (a - b) mod 2^32
 * is in 1 .. 2^31 - 1 (2^31 apart: neither). */
int imucal_seq_newer(uint32_t a, uint32_t b);

/* §7.4 on the outcome of two checks: 0 (A), 1 (B) or IMUCAL_NO_SLOT. */
uint8_t imucal_nvm_select(int a_valid, uint32_t a_seq, int b_valid, uint32_t b_seq);

/* Where the slots and the write counter live in the port's flash. Each of
 * the three regions must be erasable on its own. counter_len is a multiple
 * of 4 and at least 8: the counter is a log of u32 words programmed in order
 * (the last programmed word is the count), erased and restarted when full. */
typedef struct {
    uint32_t slot_addr[2];
    uint32_t slot_erase_len; /* erase-unit-aligned size of a slot region (>= 648) */
    uint32_t counter_addr;
    uint32_t counter_len;
    uint32_t erase_time_us;  /* worst-case erase of one slot region (responsePending) */
} imucal_nvm_layout_t;

/* The flash as the board sees it: the HAL plus the layout. */
typedef struct {
    const imucal_hal_t *hal;
    const imucal_nvm_layout_t *layout;
} imucal_flash_t;

int imucal_nvm_read_slot(const imucal_flash_t *f, unsigned slot, uint8_t out[IMUCAL_RECORD_SIZE]);
/* Commits since manufacture (0 for a blank counter). */
int imucal_nvm_write_count(const imucal_flash_t *f, uint32_t *count);
/* Set the counter (factory tools and host images). */
int imucal_nvm_set_write_count(const imucal_flash_t *f, uint32_t count);

/* Called between the steps of a commit so the caller can send
 * responsePending; the chunk size of the program steps is IMUCAL_NVM_CHUNK. */
typedef void (*imucal_progress_fn)(void *ctx);
#define IMUCAL_NVM_CHUNK 64u

/* Count the write, erase the slot, program the record with the CRC last.
 * IMUCAL_OK, IMUCAL_EFLASH (slot torn or unerased, old slot untouched) or
 * IMUCAL_EPOWER (emulated power loss). */
int imucal_nvm_commit(const imucal_flash_t *f, unsigned slot,
                      const uint8_t rec[IMUCAL_RECORD_SIZE], imucal_progress_fn progress,
                      void *ctx);

#endif
