/* The CAN link (SPEC §4): the sample splitter, the ISO-TP server on the
 * host port's CAN mode (frames as items of kind 3), and a full mailbox. */
#include <stdlib.h>

#include "imucal/can.h"
#include "imucal/status.h"
#include "imucal_host.h"
#include "runner.h"
#include "test_host.h"
#include "vectors.h"

#define NODE 5u
static imucal_host_t host;

typedef struct {
    uint32_t id;
    uint8_t d[8];
} frame_t;

static frame_t out[512];

/* The frames the board sent since the last call. */
static size_t frames(void)
{
    static uint8_t buf[8192];
    uint32_t got = imucal_host_take(&host, buf, sizeof buf), at = 0;
    size_t n = 0;
    while (at + 13u <= got && n < 512u) {
        CHECK_EQ_U(buf[at], 3);
        out[n].id = (uint32_t)(buf[at + 3] | (buf[at + 4] << 8));
        memcpy(out[n].d, buf + at + 5, 8);
        n++;
        at += 13u;
    }
    return n;
}

static void setup(void)
{
    CHECK(test_host_init(&host, "UID-CAN-TEST", "SN-CAN", NODE, NULL, NULL, 0) == 0);
    CHECK_EQ_U(imucal_host_set_can(&host, NODE, 0), IMUCAL_OK);
}

static void host_frame(const char *hex, uint64_t now)
{
    uint8_t d[8];
    unsigned i, v;
    memset(d, 0xCC, 8);
    for (i = 0; i < 8u && hex[2 * i]; i++) {
        sscanf(hex + 2 * i, "%2x", &v);
        d[i] = (uint8_t)v;
    }
    imucal_host_can_rx(&host, IMUCAL_CAN_REQUEST + NODE, d, 8, now, now);
}

static void test_sample_splitter(void)
{
    static const uint8_t s[IMUCAL_SAMPLE_LEN] = {
        0x34, 0x12,             /* seq 0x1234 */
        0x78, 0x56, 0x34, 0x12, /* t_us */
        0xC4, 0x09,             /* temp */
        1, 0, 2, 0, 3, 0,       /* gyro */
        4, 0, 5, 0, 6, 0,       /* accel */
        0x09};                  /* status */
    static const uint8_t want[3][8] = {{0x34, 0x09, 0xC4, 0x09, 0x78, 0x56, 0x34, 0x12},
                                       {0x34, 0x00, 1, 0, 2, 0, 3, 0},
                                       {0x34, 0x00, 4, 0, 5, 0, 6, 0}};
    uint8_t f[3][8];
    imucal_can_sample_frames(s, f);
    CHECK_MEM(f, want, sizeof want);
}

/* A single-frame request, a multi-frame answer paced by the host's FC. */
static void test_isotp_single_and_multi_frame(void)
{
    size_t n, i;
    uint8_t msg[128];
    setup();
    host_frame("0322f180", 1000);
    n = frames();
    CHECK_EQ_U(n, 1); /* FF only: the answer (75 bytes) waits for flow control */
    CHECK(out[0].id == IMUCAL_CAN_RESPONSE + NODE && out[0].d[0] == 0x10 && out[0].d[1] == 75);
    memcpy(msg, out[0].d + 2, 6);
    host_frame("300000", 2000); /* CTS, BS 0, STmin 0 */
    n = frames();
    CHECK_EQ_U(n, 10); /* 69 bytes in 10 CFs */
    for (i = 0; i < n; i++) {
        CHECK_EQ_U(out[i].d[0], 0x20u | ((i + 1u) & 0xFu));
        memcpy(msg + 6 + 7 * i, out[i].d + 1, i + 1 < n ? 7u : 69u - 7u * i);
    }
    CHECK(msg[0] == 0x62 && msg[1] == 0xF1 && msg[2] == 0x80);
    CHECK_MEM(msg + 3, "UID-CAN-TEST", 12);
    CHECK_EQ_U(out[n - 1].d[7], 0xCC); /* padding */
    /* BS 2 and STmin 1 ms: two CFs per FC, one per poll at 1 ms */
    host_frame("0322f180", 3000);
    CHECK_EQ_U(frames(), 1);
    host_frame("300201", 4000);
    CHECK_EQ_U(frames(), 1);
    imucal_host_can_poll(&host, 4500);
    CHECK_EQ_U(frames(), 0); /* STmin not over */
    imucal_host_can_poll(&host, 5000);
    CHECK_EQ_U(frames(), 1);
    imucal_host_can_poll(&host, 9000);
    CHECK_EQ_U(frames(), 0); /* the block is done: waiting for the next FC */
    host_frame("300000", 9000);
    CHECK_EQ_U(frames(), 8);
}

/* A multi-frame request gets FC CTS; one too long gets FC OVFLW. */
static void test_isotp_receive(void)
{
    char cf[17];
    unsigned i;
    setup();
    host_frame("100b2ef1c0414243", 1000); /* WDBI F1C0, 11 bytes */
    CHECK_EQ_U(frames(), 1);
    CHECK(out[0].d[0] == 0x30 && out[0].d[1] == 0 && out[0].d[2] == 0);
    host_frame("2144454647484950", 2000);
    CHECK_EQ_U(frames(), 1); /* delivered: the board's answer, an NRC (locked) */
    CHECK(out[0].d[0] == 0x03 && out[0].d[1] == 0x7F && out[0].d[2] == 0x2E);
    host_frame("1fff000000000000", 3000); /* 4095 bytes > the link's 1030 */
    CHECK_EQ_U(frames(), 1);
    CHECK_EQ_U(out[0].d[0], 0x32);
    CHECK_EQ_U(host.can.tp.stats.overflow, 1);
    /* a CF with the wrong sequence number drops the message */
    host_frame("100b2ef1c0414243", 4000);
    CHECK_EQ_U(frames(), 1);
    for (i = 0; i < 16u; i++)
        cf[i] = '0';
    cf[16] = 0;
    cf[0] = '2';
    cf[1] = '2';
    host_frame(cf, 5000);
    CHECK_EQ_U(frames(), 0);
    CHECK_EQ_U(host.can.tp.stats.rx_aborted, 1);
}

/* No FC within N_Bs abandons the answer; the next request is served. */
static void test_isotp_n_bs(void)
{
    setup();
    host_frame("0322f180", 1000);
    CHECK_EQ_U(frames(), 1);
    imucal_host_can_poll(&host, 1000 + IMUCAL_ISOTP_N_BS_US);
    CHECK(imucal_isotp_busy(&host.can.tp));
    imucal_host_can_poll(&host, 1001 + IMUCAL_ISOTP_N_BS_US);
    CHECK(!imucal_isotp_busy(&host.can.tp));
    CHECK_EQ_U(host.can.tp.stats.tx_aborted, 1);
    host_frame("023e00", 2000000);
    CHECK_EQ_U(frames(), 1);
    CHECK(out[0].d[0] == 0x02 && out[0].d[1] == 0x7E);
    /* a refused frame waits and goes out at the next poll */
    imucal_host_can_refuse(&host, 1);
    host_frame("023e00", 2001000);
    CHECK_EQ_U(frames(), 0);
    imucal_host_can_poll(&host, 2002000);
    CHECK_EQ_U(frames(), 1);
}

/* A full mailbox drops the sample whole; the next carries OVERRUN (§5.6). */
static void test_full_mailbox_sets_overrun(void)
{
    size_t n;
    setup();
    host_frame("021003", 1000);
    CHECK_EQ_U(frames(), 1);
    host_frame("0631010200640" "0", 2000); /* START_STREAM at 100 Hz */
    (void)frames();
    CHECK(host.board.streaming);
    imucal_host_can_refuse(&host, 1); /* the A frame of the first sample */
    imucal_host_poll(&host, 2000, 2000 + 20000); /* 3 samples due (0, 10, 20 ms) */
    n = frames();
    CHECK_EQ_U(n, 6); /* samples 1 and 2, 3 frames each */
    CHECK_EQ_U(host.board.counters.samples_dropped, 1);
    CHECK_EQ_U(out[0].id, IMUCAL_CAN_SAMPLE_A + NODE);
    CHECK_EQ_U(out[0].d[0], 1); /* seq 0 was lost */
    CHECK(out[0].d[1] & 0x04u);  /* OVERRUN */
    CHECK(!(out[3].d[1] & 0x04u));
    CHECK_EQ_U(out[1].id, IMUCAL_CAN_SAMPLE_G + NODE);
    CHECK_EQ_U(out[2].id, IMUCAL_CAN_SAMPLE_X + NODE);
}

static uint32_t recover_calls;
static uint64_t recover_at;

static void recover(void *ctx)
{
    recover_calls++;
    recover_at = ((imucal_host_t *)ctx)->now_us;
}

/* Bus-off in the middle of a multi-frame answer: the transfer is abandoned
 * and counted, nothing is sent or taken while bus-off, recovery is asked for
 * once after the hold-off, and after it the next request is served. */
static void test_bus_off_abandons_transfers_and_recovers(void)
{
    setup();
    recover_calls = 0;
    imucal_can_link_set_recover(&host.can, recover, 20000);
    host_frame("0322f180", 1000);
    CHECK_EQ_U(frames(), 1); /* FF: waiting for the host's FC */
    CHECK(imucal_can_link_busy(&host.can));
    imucal_can_link_error_state(&host.can, IMUCAL_CAN_BUS_OFF); /* from the status ISR */
    imucal_host_can_poll(&host, 2000);
    CHECK(!imucal_can_link_busy(&host.can));
    CHECK_EQ_U(host.can.stats.bus_off, 1);
    CHECK_EQ_U(host.can.stats.transfers_lost, 1);
    CHECK_EQ_U(host.can.tp.stats.tx_aborted, 1);
    host_frame("300000", 3000); /* the host's FC, and a new request: not taken */
    host_frame("023e00", 4000);
    CHECK_EQ_U(frames(), 0);
    CHECK_EQ_U(host.can.stats.frames_bus_off, 2);
    CHECK_EQ_U(host.board.counters.uds, 1); /* the first request only */
    imucal_host_can_poll(&host, 21999);
    CHECK_EQ_U(recover_calls, 0); /* the hold-off is 20 ms from the bus-off at 2 ms */
    imucal_host_can_poll(&host, 22000);
    imucal_host_can_poll(&host, 23000);
    CHECK_EQ_U(recover_calls, 1); /* once: the controller now waits 128 x 11 recessive bits */
    CHECK_EQ_U(recover_at, 22000);
    CHECK_EQ_U(host.can.stats.recoveries, 0);
    imucal_can_link_error_state(&host.can, IMUCAL_CAN_ERROR_ACTIVE);
    host_frame("023e00", 30000);
    CHECK_EQ_U(host.can.stats.recoveries, 1);
    CHECK_EQ_U(frames(), 1);
    CHECK(out[0].d[0] == 0x02 && out[0].d[1] == 0x7E);
    CHECK_EQ_U(frames(), 0);
}

/* Samples due while bus-off are refused and counted, seq counts them, and
 * the first one after the recovery carries OVERRUN (§5.6); an answer to
 * refuse and a frame waiting for a mailbox are counted too. */
static void test_bus_off_stream_counts_and_overrun(void)
{
    size_t n;
    setup();
    recover_calls = 0;
    imucal_can_link_set_recover(&host.can, NULL, 0); /* the controller recovers alone */
    host_frame("0631010200640" "0", 1000); /* START_STREAM at 100 Hz */
    (void)frames();
    imucal_host_poll(&host, 1000, 1000); /* sample 0 */
    CHECK_EQ_U(frames(), 3);
    imucal_host_can_refuse(&host, 1);
    host_frame("023e00", 2000); /* its answer waits for a mailbox */
    CHECK_EQ_U(frames(), 0);
    imucal_can_link_error_state(&host.can, IMUCAL_CAN_ERROR_PASSIVE);
    imucal_host_can_poll(&host, 2500);
    CHECK_EQ_U(host.can.stats.error_passive, 1); /* error-passive still sends */
    CHECK_EQ_U(frames(), 1);
    imucal_host_can_refuse(&host, 1);
    host_frame("023e00", 2600);
    CHECK_EQ_U(frames(), 0);
    imucal_can_link_error_state(&host.can, IMUCAL_CAN_BUS_OFF);
    imucal_host_can_poll(&host, 3000);
    CHECK_EQ_U(host.can.stats.transfers_lost, 1); /* the waiting answer */
    CHECK_EQ_U(host.can.tp.stats.tx_lost, 1);
    imucal_host_poll(&host, 3000, 1000 + 50000); /* samples 1 .. 5 due */
    imucal_host_can_poll(&host, 4000);
    CHECK_EQ_U(frames(), 0);
    CHECK_EQ_U(host.can.stats.samples_bus_off, 5);
    CHECK_EQ_U(host.board.counters.samples_dropped, 5);
    CHECK_EQ_U(recover_calls, 0);
    imucal_can_link_error_state(&host.can, IMUCAL_CAN_ERROR_ACTIVE);
    imucal_host_can_poll(&host, 5000);
    imucal_host_poll(&host, 5000, 1000 + 60000); /* sample 6 */
    n = frames();
    CHECK_EQ_U(n, 3);
    CHECK_EQ_U(out[0].id, IMUCAL_CAN_SAMPLE_A + NODE);
    CHECK_EQ_U(out[0].d[0], 6);     /* seq 1 .. 5 were dropped */
    CHECK(out[0].d[1] & 0x04u);     /* OVERRUN */
    CHECK_EQ_U(host.can.stats.recoveries, 1);
    CHECK_EQ_U(host.can.stats.error_passive, 1);
    /* a bus-off the controller left again before the link looked (ABOM):
     * still counted, and the answer it caught in flight is abandoned */
    host_frame("0322f180", 70000);
    CHECK_EQ_U(frames(), 1); /* FF */
    imucal_can_link_error_state(&host.can, IMUCAL_CAN_BUS_OFF);
    imucal_can_link_error_state(&host.can, IMUCAL_CAN_ERROR_ACTIVE);
    imucal_host_can_poll(&host, 71000);
    CHECK_EQ_U(host.can.stats.bus_off, 2);
    CHECK_EQ_U(host.can.stats.recoveries, 2);
    CHECK_EQ_U(host.can.stats.transfers_lost, 2);
    CHECK(!imucal_can_link_busy(&host.can));
    host_frame("300000", 72000); /* its FC: nothing left to send */
    CHECK_EQ_U(frames(), 0);
}

void register_can(void)
{
    test_register("can/sample_splitter", test_sample_splitter);
    test_register("can/isotp_single_and_multi_frame", test_isotp_single_and_multi_frame);
    test_register("can/isotp_receive", test_isotp_receive);
    test_register("can/isotp_n_bs_and_refused_frames", test_isotp_n_bs);
    test_register("can/full_mailbox_sets_overrun", test_full_mailbox_sets_overrun);
    test_register("can/bus_off_abandons_transfers_and_recovers",
                  test_bus_off_abandons_transfers_and_recovers);
    test_register("can/bus_off_stream_counts_and_overrun", test_bus_off_stream_counts_and_overrun);
}
