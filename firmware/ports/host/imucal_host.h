/* The host port: the imucal core behind an in-memory HAL, as a shared
 * library for Python (ctypes, mocks/cfirmware.py) and for the C tests.
 *
 * Everything a test needs to make the board deterministic is injected:
 * both clocks are arguments of every call, the seed source is a callback
 * (or a seeded splitmix64), the sensor readings are a queue the caller
 * fills, and flash faults (a failing program, a power loss at byte k) are
 * armed explicitly. Nothing here allocates: the caller owns the
 * imucal_host_t (imucal_host_sizeof() bytes).
 */
#ifndef IMUCAL_HOST_H
#define IMUCAL_HOST_H

#include <stddef.h>
#include <stdint.h>

#include "imucal/board.h"
#include "imucal/can.h"
#include "imucal/uart_link.h"

#ifdef __cplusplus
extern "C" {
#endif

#if defined(_WIN32)
#define IMUCAL_API __declspec(dllexport)
#else
#define IMUCAL_API __attribute__((visibility("default")))
#endif

#define IMUCAL_HOST_SLOT_REGION 1024u
#define IMUCAL_HOST_COUNTER_LEN 256u
#define IMUCAL_HOST_FLASH_SIZE (2u * IMUCAL_HOST_SLOT_REGION + IMUCAL_HOST_COUNTER_LEN)
#define IMUCAL_HOST_QUEUE 8192u
#define IMUCAL_HOST_TX_CAP 262144u
#define IMUCAL_HOST_MAX_SECRET 64u
#define IMUCAL_HOST_UART_QUEUE 2048u /* the UART link's transmit queue */

/* The board's identity and parameters (mirrors the Python BoardIdentity). */
typedef struct {
    uint8_t uid[12];
    uint8_t serial[16];
    uint16_t hw_version;
    uint8_t fw_version[3];
    uint8_t reserved;
    uint16_t node_id;
    uint16_t max_rate;
    uint16_t product_id;
    uint8_t model[16];
    double gyro_lsb;
    double accel_lsb;
    double temp_lsb;
    uint32_t max_backlog;
    uint32_t boot_busy_us;
    uint32_t power_off_us;
} imucal_host_identity_t;

typedef void (*imucal_host_random_fn)(void *ctx, uint8_t *buf, size_t len);

/* Link modes: UART frames into the tx buffer (default; the UART link,
 * uart_link.h), or raw UDS responses and raw 21-byte samples into the
 * capture buffer, each item prefixed with its kind (1 = UDS, 2 = sample) and
 * a u16 LE length. Bytes from the station (imucal_host_rx) always go through
 * the UART link, whose LINK_NAKs are UART frames in the tx buffer. */
#define IMUCAL_HOST_LINK_UART 0
#define IMUCAL_HOST_LINK_RAW 1
#define IMUCAL_HOST_LINK_CAN 2 /* imucal_host_set_can: frames as items of kind 3 */

/* Emulated flash parts (imucal_host_set_flash). PLAIN is the default: RAM
 * that programs 4-byte words, erases a whole region at once and takes no
 * time. The others follow the silicon (figures: worst cases assumed from
 * the data sheets, firmware/README.md "Flash rules"):
 *   F4  STM32F405: word (4 B) program, bits only 1 -> 0, no ECC; 16 KB
 *       sectors, 500 ms erase, 100 us per word.
 *   G4  STM32G4: 64-bit unit programmed once per erase (a second program is
 *       PROGERR: IMUCAL_EFLASH), a torn unit fails ECC on read; 2 KB pages,
 *       25 ms erase, 90 us per unit; slots of 2 pages.
 *   H7  STM32H743: 32-byte flash word, once per erase, ECC; 128 KB sectors,
 *       2 s erase, 200 us per word.
 * Power lost at a step (imucal_host_arm_power_step) tears that step: a
 * program unit gets half its bytes (ECC parts: the unit fails ECC), an erase
 * unit is left half erased (ECC parts: all of it fails ECC). */
#define IMUCAL_HOST_PART_PLAIN 0
#define IMUCAL_HOST_PART_F4 1
#define IMUCAL_HOST_PART_G4 2
#define IMUCAL_HOST_PART_H7 3
#define IMUCAL_HOST_META_PROGRAMMED 0x01u /* per 4-byte granule */
#define IMUCAL_HOST_META_TORN 0x02u

/* Flash faults, armed for the next `count` slot commits. */
#define IMUCAL_HOST_FAULT_NONE 0
#define IMUCAL_HOST_FAULT_FAIL 1  /* program fails after `after` bytes: 0x72 */
#define IMUCAL_HOST_FAULT_POWER 2 /* power lost after `after` bytes: no answer, reboot */

typedef struct imucal_host {
    imucal_board_t board;
    imucal_board_config_t cfg;
    imucal_hal_t hal;
    imucal_nvm_layout_t layout;
    imucal_retained_t retained;
    uint8_t secret[IMUCAL_HOST_MAX_SECRET];
    /* the flash in use: the built-in PLAIN array, or the caller's */
    uint8_t *flash;
    uint8_t *flash_meta; /* one byte per 4-byte granule */
    uint32_t flash_len;
    uint32_t part;
    uint8_t flash_mem[IMUCAL_HOST_FLASH_SIZE];
    uint8_t flash_meta_mem[IMUCAL_HOST_FLASH_SIZE / 4u];
    /* power lost at flash step power_step (erase calls and program units,
     * counted in flash_steps from the arming) */
    int power_step_armed;
    uint32_t power_step;
    uint32_t flash_steps;
    /* answer timing on the RAW link: emulated time from a request (or the
     * previous answer) to each UDS answer */
    uint64_t answer_mark_us;
    uint64_t first_answer_us;
    uint64_t max_answer_gap_us;
    uint32_t answers;
    uint32_t kicks; /* watchdog refreshes (hal->kick) */
    imucal_can_link_t can;
    uint32_t can_refuse;
    imucal_uart_link_t uart;
    uint8_t uart_queue[IMUCAL_HOST_UART_QUEUE];
    int uart_dma;           /* imucal_host_uart_dma */
    const uint8_t *dma_data; /* the transfer the emulated DMA owns */
    size_t dma_len;
    uint64_t now_us;
    uint64_t rng;
    imucal_host_random_fn random_fn;
    void *random_ctx;
    imucal_reading_t queue[IMUCAL_HOST_QUEUE];
    uint32_t q_head, q_len;
    uint32_t link_mode;
    uint32_t tx_len;
    uint32_t tx_overflow;
    uint8_t tx[IMUCAL_HOST_TX_CAP];
    int fault_mode;
    uint32_t fault_after;
    uint32_t fault_count;
    int fault_armed;
    uint32_t fault_budget;
    uint32_t resets;
    uint32_t power_losses;
    uint32_t reads_missing;
} imucal_host_t;

IMUCAL_API size_t imucal_host_sizeof(void);
/* slot_a / slot_b: 648 bytes each, or NULL for an erased slot. */
IMUCAL_API int imucal_host_init(imucal_host_t *h, const imucal_host_identity_t *id,
                                const uint8_t *secret, size_t secret_len,
                                const uint8_t *slot_a, const uint8_t *slot_b,
                                uint32_t write_count, uint64_t rng_seed, uint64_t now_us,
                                uint64_t sample_us);
IMUCAL_API void imucal_host_set_random(imucal_host_t *h, imucal_host_random_fn fn, void *ctx);
IMUCAL_API void imucal_host_set_link(imucal_host_t *h, uint32_t mode);
/* The UART link's transmitter as a DMA channel (on) or polled (off, the
 * default): with DMA each transfer owns its bytes until
 * imucal_host_uart_complete copies them to the tx buffer, completes it (as
 * the transfer-complete ISR would) and starts the next; returns its length
 * (0: none in flight). */
IMUCAL_API void imucal_host_uart_dma(imucal_host_t *h, int on);
IMUCAL_API uint32_t imucal_host_uart_complete(imucal_host_t *h);
IMUCAL_API void imucal_host_rx(imucal_host_t *h, const uint8_t *data, size_t len,
                               uint64_t now_us, uint64_t sample_us);
IMUCAL_API void imucal_host_request(imucal_host_t *h, const uint8_t *req, size_t len,
                                    uint64_t now_us, uint64_t sample_us);
IMUCAL_API void imucal_host_poll(imucal_host_t *h, uint64_t now_us, uint64_t sample_us);
/* Samples due at sample_us, with the first one's time and the rate. */
IMUCAL_API uint32_t imucal_host_due(const imucal_host_t *h, uint64_t sample_us,
                                    uint64_t *first_us, uint32_t *rate);
IMUCAL_API uint64_t imucal_host_sample_time(const imucal_host_t *h, uint64_t k);
IMUCAL_API uint64_t imucal_host_run_k(const imucal_host_t *h);
/* Queue readings for the sensor HAL; returns how many fitted. */
IMUCAL_API uint32_t imucal_host_push_readings(imucal_host_t *h, const imucal_reading_t *r,
                                              uint32_t n);
/* Move up to cap bytes of output (UART bytes or capture items) to out. */
IMUCAL_API uint32_t imucal_host_take(imucal_host_t *h, uint8_t *out, uint32_t cap);
IMUCAL_API uint32_t imucal_host_pending_output(const imucal_host_t *h);
IMUCAL_API int imucal_host_read_slot(imucal_host_t *h, unsigned slot, uint8_t *out);
IMUCAL_API uint32_t imucal_host_write_count(imucal_host_t *h);
IMUCAL_API void imucal_host_arm_fault(imucal_host_t *h, int mode, uint32_t after,
                                      uint32_t count);
/* Bytes of flash (mem) a part needs; its meta buffer is a quarter of that. */
IMUCAL_API uint32_t imucal_host_part_flash_len(uint32_t part);
/* Switch the board to an emulated part on the caller's buffers (both live
 * as long as h), lay slot_a / slot_b (or erased) and the counter out as the
 * core does, and boot again. IMUCAL_EINVAL for an unknown part or short
 * buffers. */
IMUCAL_API int imucal_host_set_flash(imucal_host_t *h, uint32_t part, uint8_t *mem,
                                     uint32_t mem_len, uint8_t *meta, uint32_t meta_len,
                                     const uint8_t *slot_a, const uint8_t *slot_b,
                                     uint32_t write_count);
/* CAN (SPEC §4) through the C ISO-TP server and sample splitter: node_id
 * 1 .. 63; frames the board sends come out of imucal_host_take as items
 * (kind 3, length 10: id u16 LE, 8 data bytes). */
#define IMUCAL_HOST_CAN_RAW_SAMPLES 1u /* samples stay raw items (a fleet frames them) */
IMUCAL_API int imucal_host_set_can(imucal_host_t *h, uint16_t node_id, uint32_t flags);
IMUCAL_API void imucal_host_can_rx(imucal_host_t *h, uint32_t id, const uint8_t *data,
                                   size_t dlc, uint64_t now_us, uint64_t sample_us);
IMUCAL_API void imucal_host_can_poll(imucal_host_t *h, uint64_t now_us);
/* 1 while the ISO-TP server sends or receives a multi-frame message. */
IMUCAL_API int imucal_host_can_busy(const imucal_host_t *h);
/* The emulated controller refuses the next `frames` frames (full mailboxes). */
IMUCAL_API void imucal_host_can_refuse(imucal_host_t *h, uint32_t frames);

/* Power is lost at flash step k from now (0: the next erase or unit). */
IMUCAL_API void imucal_host_arm_power_step(imucal_host_t *h, uint32_t k);
/* Field updates (§8.7): policy (NULL: SPEC's), readings due while idle, and
 * taking at most max_n of them from the reading queue. */
IMUCAL_API void imucal_host_set_field_policy(imucal_host_t *h, const imucal_field_policy_t *p);
IMUCAL_API uint32_t imucal_host_field_due(const imucal_host_t *h, uint64_t now_us,
                                          uint64_t sample_us, uint64_t *first_us,
                                          double *rate_hz);
IMUCAL_API uint32_t imucal_host_field_run(imucal_host_t *h, uint64_t now_us, uint64_t sample_us,
                                          uint32_t max_n);
IMUCAL_API void imucal_host_power_cycle(imucal_host_t *h, uint64_t now_us, uint64_t sample_us);
IMUCAL_API void imucal_host_encode_sample(const imucal_host_t *h, const imucal_reading_t *r,
                                          uint16_t seq, uint32_t t_us, uint8_t extra,
                                          uint8_t *out);
/* A snapshot of board state for tests: session, unlocked, streaming,
 * active slot, staged, attempts, lockout, boots, run rate, sent. */
typedef struct {
    uint8_t session, unlocked, streaming, active_slot, staged, lockout, has_comp;
    uint8_t reserved;
    uint32_t attempts, boots, sent, resets, power_losses, samples, samples_dropped;
    uint16_t run_rate, stream_rate, seq;
    uint16_t reserved2;
    uint32_t rx_frames, rx_oversize, rx_cobs, rx_short, rx_crc, rx_bytes;
    uint32_t unknown_type, bad_length, host_samples, uds_requests;
    uint32_t naks, field_writes, commits, flash_failures;
} imucal_host_status_t;
IMUCAL_API void imucal_host_status(const imucal_host_t *h, imucal_host_status_t *out);

/* Sizes of the core's objects, for Python buffers. */
IMUCAL_API size_t imucal_host_sizeof_rx(void);
IMUCAL_API size_t imucal_host_sizeof_board(void);

#ifdef __cplusplus
}
#endif

#endif
