/* The board's CAN link, SPEC §4: the sample splitter and UDS over ISO-TP.
 *
 * A sample goes out as three classic frames A (0x100 + n: seq8, status,
 * temp, t_us), G (0x140 + n: seq8, 0, gyro) and X (0x180 + n: seq8, 0,
 * accel), in that order, seq8 the low byte of the §3 counter. UDS requests
 * arrive on 0x600 + n and answers leave on 0x680 + n through the ISO-TP
 * server (isotp.h). imucal_can_link_init makes the link the board's
 * (cfg->link, link.h), so the core's stream and services run unchanged; a
 * controller whose mailboxes are full refuses frames (can_tx returns
 * IMUCAL_EAGAIN): a sample whose A frame is refused is dropped whole and the
 * next one carries OVERRUN (§5.6), ISO-TP frames wait.
 *
 * Bus-off (ISO 11898-1: the transmit error counter passed 255). The port
 * reports every change of its controller's error state with
 * imucal_can_link_error_state (bxCAN ESR.EPVF/BOFF, FDCAN PSR.EP/BO; safe
 * in the controller's status-change ISR); the link acts on it at its next
 * poll or frame (a bus-off left again before that still counts):
 *  - entering bus-off: the ISO-TP transfers in progress (an answer being
 *    sent, a frame waiting for a mailbox, a request being received) are
 *    abandoned and counted (stats.transfers_lost; the host's N_Bs / N_Cr
 *    and its retry recover them, SPEC §5.11);
 *  - while bus-off: the link sends nothing and takes no frame; samples are
 *    refused (stats.samples_bus_off; the board counts them dropped, seq
 *    counts them, the first sample after the recovery carries OVERRUN, §5.6),
 *    answers are refused (stats.uds_bus_off) and received frames dropped
 *    (stats.frames_bus_off);
 *  - recovery: after holdoff_us of bus-off the link calls the port's recover
 *    hook once (bxCAN with ABOM = 0: INRQ set then cleared; FDCAN: CCCR.INIT
 *    cleared; the hook also aborts the mailboxes still pending, whose frames
 *    are stale). The controller then waits for 128 occurrences of 11
 *    recessive bits, as ISO 11898-1 requires, and becomes error-active; the
 *    port reports that and the link runs again (stats.recoveries). With no
 *    hook (bxCAN ABOM = 1) the controller recovers on its own.
 * Error-passive changes nothing but a count: the node still sends.
 */
#ifndef IMUCAL_CAN_H
#define IMUCAL_CAN_H

#include <stddef.h>
#include <stdint.h>

#include "imucal/board.h"
#include "imucal/isotp.h"

#ifdef __cplusplus
extern "C" {
#endif

#define IMUCAL_CAN_SAMPLE_A 0x100u
#define IMUCAL_CAN_SAMPLE_G 0x140u
#define IMUCAL_CAN_SAMPLE_X 0x180u
#define IMUCAL_CAN_REQUEST 0x600u
#define IMUCAL_CAN_RESPONSE 0x680u
#define IMUCAL_CAN_RX_MAX 1030u /* the longest request: WriteDataByIdentifier of a record */

/* The A, G, X frames of one §3 sample (21 bytes). */
void imucal_can_sample_frames(const uint8_t sample[IMUCAL_SAMPLE_LEN], uint8_t out[3][8]);

/* The controller's error state (ISO 11898-1 fault confinement). */
typedef enum {
    IMUCAL_CAN_ERROR_ACTIVE = 0,
    IMUCAL_CAN_ERROR_PASSIVE = 1,
    IMUCAL_CAN_BUS_OFF = 2
} imucal_can_state_t;

/* Ask the controller to leave bus-off (called with the link's ctx). */
typedef void (*imucal_can_recover_fn)(void *ctx);

/* The default time in bus-off before the link asks for recovery: 10 ms, a
 * usual first-level bus-off recovery time (AUTOSAR CanSM). */
#define IMUCAL_CAN_RECOVER_HOLDOFF_US 10000u

typedef struct {
    uint32_t samples_refused; /* samples whose A frame the controller refused */
    uint32_t samples_bus_off; /* samples refused while bus-off */
    uint32_t uds_bus_off;     /* UDS answers refused while bus-off */
    uint32_t frames_bus_off;  /* received frames dropped while bus-off */
    uint32_t transfers_lost;  /* ISO-TP messages abandoned at a bus-off */
    uint32_t bus_off;         /* bus-off events */
    uint32_t recoveries;      /* bus-off left */
    uint32_t recover_calls;   /* recover hook called */
    uint32_t error_passive;   /* error-passive entered */
} imucal_can_link_stats_t;

typedef struct {
    imucal_board_t *board;
    uint16_t node_id;     /* 1 .. 63 */
    imucal_can_tx_fn can_tx;
    void *ctx;
    imucal_can_recover_fn recover;
    uint32_t holdoff_us;
    imucal_isotp_config_t tp_cfg;
    imucal_isotp_t tp;
    uint64_t now_us, sample_us; /* of the frame being handled */
    imucal_can_link_stats_t stats;
    volatile uint8_t reported;  /* imucal_can_state_t, as the port last reported it */
    volatile uint32_t bus_off_reports; /* bus-offs the port reported */
    uint32_t bus_off_seen;      /* of them, acted on */
    uint8_t state;              /* the state the link acts on */
    uint8_t recover_asked;
    uint64_t bus_off_us;        /* when the link saw the bus-off */
    uint8_t rx[IMUCAL_CAN_RX_MAX];
    uint8_t tx[IMUCAL_UDS_MAX];
} imucal_can_link_t;

/* Set up the link for node_id and make it cfg's (before imucal_board_init,
 * which keeps cfg). IMUCAL_EINVAL for a node id outside 1 .. 63. */
int imucal_can_link_init(imucal_can_link_t *l, imucal_board_config_t *cfg, uint16_t node_id,
                         imucal_can_tx_fn can_tx, void *ctx);
/* The board the link serves (after imucal_board_init). */
void imucal_can_link_bind(imucal_can_link_t *l, imucal_board_t *b);
/* A frame from the bus (any id: the link takes its own request id). */
void imucal_can_link_rx(imucal_can_link_t *l, uint32_t id, const uint8_t *data, size_t dlc,
                        uint64_t now_us, uint64_t sample_us);
/* ISO-TP timers, pacing and refused frames, bus-off handling; call with
 * imucal_board_poll. */
void imucal_can_link_poll(imucal_can_link_t *l, uint64_t now_us);
/* The controller's error state changed (ISR-safe: the link acts on it at
 * its next poll or frame). */
void imucal_can_link_error_state(imucal_can_link_t *l, imucal_can_state_t state);
/* The port's request to leave bus-off and the time in bus-off before it
 * (IMUCAL_CAN_RECOVER_HOLDOFF_US by default); recover NULL: the controller
 * recovers on its own. */
void imucal_can_link_set_recover(imucal_can_link_t *l, imucal_can_recover_fn recover,
                                 uint32_t holdoff_us);
/* 1 while an answer is being sent or a frame waits for a mailbox. */
int imucal_can_link_busy(const imucal_can_link_t *l);

#ifdef __cplusplus
}
#endif

#endif
