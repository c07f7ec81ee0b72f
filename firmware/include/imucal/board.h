/* The board: framing, the UDS server, NVM, compensation and the stream,
 * tied together over the HAL (SPEC §3, §5.4 - §5.6, §7.4, §8.6).
 *
 * A port's main loop is three calls:
 *
 *     imucal_board_init(&board, &cfg, &hal, &layout, retained, now, now);
 *     for (;;) {
 *         while (uart has a byte) imucal_board_rx(&board, &byte, 1, now);
 *         imucal_board_poll(&board, now, now);
 *     }
 *
 * Two time arguments, because the Python mock boards run the sample clock
 * (the chamber simulation) faster than the service timers (S3, lockout);
 * on a real board both are the same microsecond clock.
 *
 * The whole board lives in one caller-owned imucal_board_t (no heap):
 * 5,552 B on Cortex-M4 (sizeof, arm-none-eabi-gcc -Os), dominated by the
 * receive buffer (1,068 B), the response buffer (1,024 B), the staged record
 * and the staging buffer (648 B each), the field loop (536 B), the active
 * calibration (456 B), the pushed-reading FIFO (384 B) and the fit scratch
 * (280 B); firmware/README.md lists it (firmware/tools/figures.py measures
 * it). Stack: 932 B worst case on the M4 image (firmware/tools/stack.py,
 * -fstack-usage -fcallgraph-info=su, port and interrupt included); rerun it
 * on your port (the netduinoplus2 linker script keeps 2 KiB for the stack).
 *
 * The implementation: board.c (init, boot, resets, the serial link),
 * board_dids.c, board_mem.c (COMMIT, VERIFY, §5.10), board_stream.c,
 * board_field.c, sharing src/board_priv.h.
 */
#ifndef IMUCAL_BOARD_H
#define IMUCAL_BOARD_H

#include <stddef.h>
#include <stdint.h>

#include "imucal/estimator.h"
#include "imucal/field.h"
#include "imucal/framing.h"
#include "imucal/hal.h"
#include "imucal/nvm.h"
#include "imucal/uds.h"

#ifdef __cplusplus
extern "C" {
#endif

#define IMUCAL_IDENTITY_LEN 72u
#define IMUCAL_SAMPLE_LEN 21u
#define IMUCAL_PROTOCOL_VERSION 0x0101u /* SPEC v1.1 */
#define IMUCAL_FIELD_STATE_LEN 588u    /* DID 0xF1A4, region 0x5000 (§8.7) */
#define IMUCAL_RATE_MIN 1u
#define IMUCAL_RATE_MAX 1000u
#define IMUCAL_RATE_DEFAULT 100u
/* One §3 sample on a UART, 8N1: COBS(type + 21 + CRC-16) + 0x00 = 26 bytes. */
#define IMUCAL_UART_SAMPLE_BITS 260u
/* On CAN: three 8-byte frames of 135 bits worst case (SPEC §4). */
#define IMUCAL_CAN_SAMPLE_BITS 405u

/* §3 status bits */
#define IMUCAL_ST_COMPENSATED 0x01u
#define IMUCAL_ST_SATURATED 0x02u
#define IMUCAL_ST_OVERRUN 0x04u
#define IMUCAL_ST_NO_CAL 0x08u
#define IMUCAL_ST_OUT_OF_RANGE 0x10u
#define IMUCAL_INVALID_RAW (-32768)

/* What the board says about itself (DID 0xF180) and how it runs. */
typedef struct {
    uint8_t uid[IMUCAL_UID_LEN];
    uint8_t serial[16];      /* ASCII, NUL padded */
    uint16_t hw_version;
    uint8_t fw_version[3];
    uint16_t node_id;
    double gyro_lsb;         /* dps per LSB; sent as f32, used as double */
    double accel_lsb;        /* g per LSB */
    double temp_lsb;         /* degC per LSB (0.01) */
    uint16_t max_rate;       /* clamped to 1 .. 1000, and to what the link carries */
    uint16_t product_id;
    uint8_t model[16];       /* ASCII, NUL padded */
    const uint8_t *secret;   /* the product secret (>= 16 bytes) */
    size_t secret_len;
    uint32_t max_backlog;    /* samples held when the caller falls behind (0: 2000) */
    /* Host emulation only (0 on a real board): after a reset the board
     * answers 0x10 for boot_busy_us; after a power loss for power_off_us. */
    uint32_t boot_busy_us;
    uint32_t power_off_us;
    /* The link's bit rate (UART baud, CAN bitrate; 0: not checked) and the
     * bits of one sample on it (0: IMUCAL_UART_SAMPLE_BITS; the CAN link sets
     * IMUCAL_CAN_SAMPLE_BITS): max_rate is capped so the stream takes at most
     * 80 % of the link, and DID F180 reports the cap. */
    uint32_t link_bits_per_s;
    uint32_t sample_bits;
    /* 1: readings are pushed (imucal_board_reading) from the IMU's own
     * data-ready / FIFO path instead of pulled with hal->sensor_read. */
    uint8_t push_readings;
    /* 1: the core never resets on its own after an ECUReset answer; the
     * port flushes its link and calls imucal_board_reset (reset_due). */
    uint8_t port_resets;
    /* The link, a small vtable (NULL = UART framing through hal->uart_tx):
     * uds_out sends one UDS answer; sample_out one §3 sample and returns
     * IMUCAL_OK, or IMUCAL_EAGAIN when the link had no room (a full CAN
     * mailbox): the sample is counted dropped and the next carries OVERRUN.
     * imucal_can_link_init (can.h) fills them for CAN. */
    void (*uds_out)(void *ctx, const uint8_t *resp, size_t len);
    int (*sample_out)(void *ctx, const uint8_t sample[IMUCAL_SAMPLE_LEN]);
    void *link_ctx;
    /* §8.7 numbers; NULL = SPEC's. */
    const imucal_field_policy_t *field_policy;
} imucal_board_config_t;

/* The field-update loop's RAM (§8.7): the live gyro state and one window. */
typedef struct {
    uint8_t enabled;      /* rule 1: the running record has FIELD and usable parameters */
    uint8_t have_window;
    uint8_t slot;         /* the record the state started from or was last written to */
    uint32_t base_seq;
    uint32_t windows, points, unsaved, writes;
    double rate_hz;       /* field sample rate */
    uint64_t win;         /* index of the window being summed */
    uint64_t next_us, k;  /* field sample k is due at next_us + k / rate */
    uint64_t boot_us, last_write_us, win_last_us;
    imucal_est_config_t cfg;
    imucal_window_t w;
    double gyro[IMUCAL_STATE_LEN];
} imucal_field_t;

/* The active calibration, as the sample loop uses it. */
typedef struct {
    imucal_fit_t fit[2];  /* gyro, accel */
    uint8_t fit_ok[2];    /* 0: that sensor runs uncompensated (§5.8) */
    double t_min, t_max;
} imucal_comp_t;

typedef struct {
    uint32_t uds;
    uint32_t host_samples; /* SAMPLE payloads from the host: ignored */
    uint32_t unknown_type;
    uint32_t bad_length;
    uint32_t samples;      /* samples sent */
    uint32_t samples_dropped;
    uint32_t boots;
    uint32_t commits;
    uint32_t naks;         /* LINK_NAKs sent (§1 rule 7) */
    uint32_t field_writes; /* NVM writes of field updates, taken or not */
    uint32_t flash_failures; /* COMMITs answered 0x72 */
    uint32_t readings_skipped; /* pushed readings no sample used (IMU faster, or FIFO full) */
} imucal_board_counters_t;

#define IMUCAL_PUSH_FIFO 16u /* pushed readings held between two polls */

typedef struct {
    const imucal_board_config_t *cfg;
    const imucal_hal_t *hal;
    imucal_flash_t flash;
    imucal_uds_config_t uds_cfg;
    imucal_uds_t uds;
    imucal_retained_t *retained;
    imucal_rx_t rx;
    imucal_board_counters_t counters;
    uint8_t identity[IMUCAL_IDENTITY_LEN];
    uint16_t max_rate;
    /* NVM */
    uint8_t active_slot;  /* IMUCAL_NO_SLOT when none was valid at boot */
    uint8_t staged;
    uint8_t has_comp;
    uint8_t numerics_ok;  /* imucal_numerics_selftest passed at init */
    uint32_t active_seq;  /* the running record's sequence (0 without one) */
    imucal_comp_t comp;
    /* Scratch of imucal_bd_run_record (boot, field write-back): the decoded
     * state of the sensor being fitted, kept off the stack (it was 280 B of
     * the worst-case chain, firmware/tools/stack.py). Not reentrant, and
     * meaningless outside that call. */
    double fit_state[IMUCAL_STATE_LEN];
    /* §8.6 v1.1: the LSB fraction (16 fractional bits) each axis carries to
     * the next sample; [0] gyro, [1] accel. 0 at boot and at stream start. */
    int64_t residual[2][3];
    /* stream */
    uint8_t streaming;
    uint8_t streamed;     /* a stream ran since boot: a host is attached (§8.7 rule 3) */
    uint8_t overrun;
    uint16_t seq;
    uint16_t run_rate;
    uint32_t sent;
    uint64_t run_t0_us;
    uint64_t run_k;
    uint64_t boot_sample_us;
    uint64_t sample_now_us;
    /* a request in progress */
    uint8_t reset_pending;
    uint8_t pending_sent;
    uint8_t req_sid;
    uint64_t req_us;
    uint64_t last_pending_us;
    uint8_t stage[IMUCAL_RECORD_SIZE];
    uint8_t buffer[IMUCAL_RECORD_SIZE]; /* v1.1 staging buffer, region 0x4000 (§5.10) */
    /* field updates (§8.7) */
    imucal_field_policy_t policy;
    imucal_field_t field;
    uint8_t host_seen;
    uint64_t host_seen_us; /* real time of the last UDS request (any boot) */
    uint8_t tx[1u + IMUCAL_UDS_MAX]; /* type byte + one response; also scratch */
    /* pushed readings (cfg->push_readings), oldest first */
    imucal_reading_t push_r[IMUCAL_PUSH_FIFO];
    uint64_t push_t[IMUCAL_PUSH_FIFO];
    uint8_t push_head, push_len;
} imucal_board_t;

/* Boot: pick the NVM slot (§7.4), load the calibration, default session.
 * retained must survive resets (not power cycles); see imucal_retained_t. */
int imucal_board_init(imucal_board_t *b, const imucal_board_config_t *cfg,
                      const imucal_hal_t *hal, const imucal_nvm_layout_t *layout,
                      imucal_retained_t *retained, uint64_t now_us, uint64_t sample_us);

/* Bytes from the station's UART; complete requests are answered at once. */
void imucal_board_rx(imucal_board_t *b, const uint8_t *data, size_t len, uint64_t now_us,
                     uint64_t sample_us);

/* One UDS request without framing (CAN / ISO-TP ports, tests). */
void imucal_board_request(imucal_board_t *b, const uint8_t *req, size_t len, uint64_t now_us,
                          uint64_t sample_us);

/* Bounded work per call: send up to IMUCAL_POLL_MAX_SAMPLES of the samples
 * due at sample_us or, while not streaming, run up to IMUCAL_FIELD_RUN_MAX
 * field readings; kicks the watchdog. Returns 1 when more is due (call
 * again before sleeping), 0 when the board is idle. */
#define IMUCAL_POLL_MAX_SAMPLES 32u
#define IMUCAL_FIELD_RUN_MAX 256u
int imucal_board_poll(imucal_board_t *b, uint64_t now_us, uint64_t sample_us);

/* Ports with cfg->port_resets: an ECUReset was answered and the board waits
 * for the port to flush its link (UART FIFO, DMA, CAN mailboxes), then to
 * call imucal_board_reset, which calls hal->reset (on a host port, reboots
 * in place). Without port_resets the core resets right after the answer. */
int imucal_board_reset_due(const imucal_board_t *b);
void imucal_board_reset(imucal_board_t *b, uint64_t now_us);

/* How many samples are due at sample_us, and the time of the first (for
 * ports that produce readings on demand, like the host's mock physics). */
uint32_t imucal_board_due(const imucal_board_t *b, uint64_t sample_us, uint64_t *first_us,
                          uint64_t *step_num_us);
/* Field updates (§8.7) while the board idles: how many readings are due at
 * sample_us (0 when disabled or a host is attached), the time of the first
 * and the rate; run takes at most max_n of them, and never more than
 * IMUCAL_FIELD_RUN_MAX (imucal_board_poll runs them while not streaming). */
uint32_t imucal_board_field_due(const imucal_board_t *b, uint64_t now_us, uint64_t sample_us,
                                uint64_t *first_us, double *rate_hz);
uint32_t imucal_board_field_run(imucal_board_t *b, uint64_t now_us, uint64_t sample_us,
                                uint32_t max_n);

/* Time (sample clock, us) of stream sample k of the current run. */
uint64_t imucal_board_sample_time(const imucal_board_t *b, uint64_t k);

/* Compensate (§8.6, carrying each axis' LSB fraction in residual, which the
 * stream keeps in b->residual) and encode one reading as the §3 sample. */
void imucal_board_encode_sample(const imucal_board_t *b, const imucal_reading_t *r,
                                uint16_t seq, uint32_t t_us, uint8_t extra_status,
                                int64_t residual[2][3], uint8_t out[IMUCAL_SAMPLE_LEN]);

/* §8.6 v1.1 on one axis: q = rint(corr_lsb * 2^16), v = r + raw * 2^16 - q,
 * out = floor((v + 2^15) / 2^16), r = v - out * 2^16; beyond +-32767 the
 * output clamps, r = 0 and *sat is set. A raw of -32768 (read failed) or a
 * non-finite correction passes through and keeps r. */
int16_t imucal_compensate_axis(int16_t raw, double corr_lsb, int64_t *r, int *sat);

/* Push one IMU reading taken at t_us (the sample clock of imucal_board_poll)
 * from the main loop, e.g. for each entry of the IMU's FIFO after its
 * data-ready interrupt (cfg->push_readings = 1). A sample due at t uses the
 * newest reading taken at or before t, each reading at most once: none since
 * the last sample gives "read failed" (-32768), never a duplicate; readings
 * no sample used are counted (readings_skipped). Not for an ISR. */
void imucal_board_reading(imucal_board_t *b, const imucal_reading_t *r, uint64_t t_us);

/* Power-cycle now: retained RAM is lost (host emulation of a power switch). */
void imucal_board_power_cycle(imucal_board_t *b, uint64_t now_us, uint64_t sample_us);

#ifdef __cplusplus
}
#endif

#endif
