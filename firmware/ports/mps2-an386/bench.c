/* Instruction counts of the core on Cortex-M4, for firmware/README.md.
 *
 * Run under `qemu-system-arm -M mps2-an386 -icount shift=0`: every guest
 * instruction is then 1 ns of virtual time, and SysTick counts SYSCLK
 * (25 MHz) in virtual time, so instructions = ticks * 40. Each figure is
 * the mean over N calls with the loop's own cost (a call of an empty
 * function with the same arguments) subtracted; "calib" checks the 40 with
 * a loop of known length. Lines: "name ticks n", then "done".
 */
#include <stdint.h>
#include <string.h>

#include "imucal/board.h"
#include "imucal/estimator.h"
#include "imucal/fmath.h"
#include "imucal/status.h"
#include "imucal/uart_link.h"
#include "mps2.h"

#define IMUCAL_REAL float
#define IMUCAL_UPDATE_FN update_f32
#include "../../src/estimator_update.inc"
#undef IMUCAL_REAL
#undef IMUCAL_UPDATE_FN

#define N_UPDATE 1000
#define N_FIT 100

static double st64[35];
static float st32[35];
static double temps[N_UPDATE];
static float temps32[N_UPDATE];
static double ys[N_UPDATE][3];
static float ys32[N_UPDATE][3];
static volatile int sink;

__attribute__((noinline)) static int empty_add(const imucal_est_config_t *c, double *s, double t,
                                               const double *y, int gate)
{
    (void)c;
    (void)s;
    (void)t;
    (void)y;
    return gate;
}

static void report(const char *name, uint64_t ticks, uint32_t n)
{
    mps2_puts(name);
    mps2_puts(" ");
    mps2_put_u32((uint32_t)ticks);
    mps2_puts(" ");
    mps2_put_u32(n);
    mps2_puts("\n");
}

static void calib(void)
{
    uint64_t t0 = mps2_ticks(), t1;
    uint32_t n = 200000u;
    __asm volatile("1: subs %0, %0, #1\n bne 1b\n" : "+r"(n) : : "cc");
    t1 = mps2_ticks();
    report("calib_400000_insns", t1 - t0, 1);
}

static void fill(double spread)
{
    int i;
    for (i = 0; i < N_UPDATE; i++) {
        /* alternate far apart so every point passes the dT gate */
        temps[i] = (i % 2 ? 30.0 : 20.0) + spread * (double)(i % 7) / 7.0;
        temps32[i] = (float)temps[i];
        ys[i][0] = 0.01 * temps[i];
        ys[i][1] = -0.02 * temps[i];
        ys[i][2] = 0.5;
        ys32[i][0] = (float)ys[i][0];
        ys32[i][1] = (float)ys[i][1];
        ys32[i][2] = (float)ys[i][2];
    }
}

static uint64_t loop_cost(const imucal_est_config_t *cfg)
{
    uint64_t t0 = mps2_ticks();
    int i;
    for (i = 0; i < N_UPDATE; i++)
        sink += empty_add(cfg, st64, temps[i], ys[i], 1);
    return mps2_ticks() - t0;
}

static void bench_update(const char *name, imucal_est_config_t *cfg, uint64_t base)
{
    uint64_t t0, t1;
    int i;
    imucal_est_clear(st64);
    t0 = mps2_ticks();
    for (i = 0; i < N_UPDATE; i++)
        sink += imucal_est_add(cfg, st64, temps[i], ys[i], 1);
    t1 = mps2_ticks();
    report(name, t1 - t0 - base, N_UPDATE);
}

static void bench_update_f32(const char *name, float n_cap, uint64_t base)
{
    uint64_t t0, t1;
    int i;
    for (i = 0; i < 34; i++)
        st32[i] = 0.0f;
    st32[34] = (float)imucal_nan();
    t0 = mps2_ticks();
    for (i = 0; i < N_UPDATE; i++)
        sink += update_f32(st32, temps32[i], ys32[i], 25.0f, 25.0f, 1.0f, n_cap, 0.9f, 1);
    t1 = mps2_ticks();
    report(name, t1 - t0 - base, N_UPDATE);
}

static void bench_fit(const char *name, imucal_est_config_t *cfg, imucal_model_t model)
{
    imucal_fit_t fit;
    uint64_t t0, t1;
    int i;
    t0 = mps2_ticks();
    for (i = 0; i < N_FIT; i++)
        sink += imucal_est_fit(cfg, st64, model, &fit);
    t1 = mps2_ticks();
    report(name, t1 - t0, N_FIT);
}

/* A board to time the per-sample work: HAL stubs, RAM flash. */
static uint8_t flash[4096];
static imucal_uart_link_t link;
static uint8_t link_queue[IMUCAL_UART_LINK_MIN_BUF];
static void tx_stub(void *c, const uint8_t *d, size_t n)
{
    (void)c;
    (void)d;
    (void)n;
    imucal_uart_link_tx_done(&link);
}
static int rd(void *c, uint32_t a, uint8_t *b, size_t n)
{
    (void)c;
    memcpy(b, flash + a, n);
    return 0;
}
static int er(void *c, uint32_t a, size_t n)
{
    (void)c;
    memset(flash + a, 0xFF, n);
    return 0;
}
static int pg(void *c, uint32_t a, const uint8_t *d, size_t n)
{
    (void)c;
    memcpy(flash + a, d, n);
    return 0;
}
static uint64_t now_stub(void *c)
{
    (void)c;
    return 0;
}
static int sens(void *c, uint64_t t, imucal_reading_t *r)
{
    (void)c;
    (void)t;
    (void)r;
    return IMUCAL_EAGAIN;
}
static void rst(void *c, imucal_reset_kind_t k)
{
    (void)c;
    (void)k;
}
static void rnd(void *c, uint8_t *b, size_t n)
{
    (void)c;
    memset(b, 0x5A, n);
}
static const imucal_hal_t hal = {rd, er, pg, now_stub, sens, rst, rnd, NULL, NULL};
static const imucal_nvm_layout_t layout = {{0, 1024}, 1024, 2048, 256, 0, 4, 0, 0};
static imucal_board_t board;
static imucal_board_config_t bcfg;
static imucal_retained_t retained;

static void bench_board(imucal_est_config_t *cfg)
{
    uint8_t *rec = flash;
    uint8_t out[21];
    imucal_reading_t r;
    uint64_t t0, t1;
    int i;
    static const uint8_t secret[32] = "IMUCAL demo secret, not for prod";
    memset(flash, 0xFF, sizeof flash);
    /* a record with the bench state, so the board compensates */
    memcpy(rec, "IMUC", 4);
    imucal_put_u16(rec + 4, 1);
    imucal_put_u16(rec + 6, 648);
    imucal_put_u32(rec + 8, 1);
    imucal_put_f32(rec + 28, 25.0f);
    imucal_put_f32(rec + 32, 25.0f);
    imucal_put_f32(rec + 36, 1.0f);
    imucal_put_f32(rec + 40, 3000.0f);
    imucal_put_f32(rec + 44, 0.9f);
    imucal_put_f32(rec + 48, -20.0f);
    imucal_put_f32(rec + 52, 85.0f);
    imucal_put_f32(rec + 56, 2.0f);
    memset(rec + 12, 0, 16); /* uid (the board's: zeros), model, flags, reserved */
    rec[25] = 1;
    memset(rec + 60, 0, 24);
    for (i = 0; i < 35; i++) {
        imucal_put_f64(rec + 84 + 8 * i, st64[i]);
        imucal_put_f64(rec + 364 + 8 * i, st64[i]);
    }
    imucal_nvm_seal(rec);
    bcfg.gyro_lsb = 1.0 / 131.0;
    bcfg.accel_lsb = 1.0 / 16384.0;
    bcfg.temp_lsb = 0.01;
    bcfg.max_rate = 1000;
    bcfg.secret = secret;
    bcfg.secret_len = sizeof secret;
    (void)cfg;
    imucal_uart_link_init(&link, &bcfg, link_queue, sizeof link_queue, tx_stub, NULL);
    imucal_board_init(&board, &bcfg, &hal, &layout, &retained, 0, 0);
    imucal_uart_link_bind(&link, &board);
    report("board_calibrated", (uint64_t)(board.has_comp && board.comp.fit_ok[0] && board.comp.fit_ok[1]), 1);
    r.temp = 3000;
    r.gyro[0] = 120;
    r.gyro[1] = -40;
    r.gyro[2] = 7;
    r.accel[0] = 100;
    r.accel[1] = -200;
    r.accel[2] = 16384;
    r.flags = 0;
    t0 = mps2_ticks();
    for (i = 0; i < N_UPDATE; i++)
        imucal_board_encode_sample(&board, &r, (uint16_t)i, (uint32_t)i, 0, board.residual, out);
    t1 = mps2_ticks();
    report("sample_compensate_encode", t1 - t0, N_UPDATE);
    {
        /* one whole request through the UART path: 22 F1 80 in a frame */
        static const uint8_t frame[] = {0x07, 0x01, 0x22, 0xF1, 0x80, 0xAB, 0xAA, 0x00};
        t0 = mps2_ticks();
        for (i = 0; i < N_FIT; i++)
            imucal_uart_link_rx(&link, frame, sizeof frame, 0, 0);
        t1 = mps2_ticks();
        report("uds_read_identity_framed", t1 - t0, N_FIT);
    }
    {
        uint8_t key[16], seed[16];
        memset(seed, 0xA5, sizeof seed);
        t0 = mps2_ticks();
        for (i = 0; i < 10; i++)
            imucal_uds_key(secret, sizeof secret, bcfg.uid, seed, key);
        t1 = mps2_ticks();
        sink += key[0];
        report("security_key_hmac", t1 - t0, 10);
    }
    report("sizeof_board", sizeof(imucal_board_t), 1);
    report("sizeof_rx", sizeof(imucal_rx_t), 1);
    report("sizeof_uart_link", sizeof(imucal_uart_link_t), 1);
    report("sizeof_state_2_sensors", 2 * 35 * sizeof(double), 1);
    report("sizeof_comp", sizeof(imucal_comp_t), 1);
    report("sizeof_uds", sizeof(imucal_uds_t), 1);
}

int main(void)
{
    imucal_est_config_t cfg;
    uint64_t base;
    mps2_clock_init();
    mps2_uart_init(UART0, 115200u);
    calib();
    imucal_est_config_default(&cfg);
    cfg.decay = (double)0.9f;
    fill(0.5);
    base = loop_cost(&cfg);
    report("loop_overhead", base, N_UPDATE);
    bench_update("update_f64", &cfg, base);
    cfg.n_cap = 2.0; /* every point decays its piece */
    bench_update("update_f64_decay", &cfg, base);
    cfg.n_cap = 3000.0;
    bench_update_f32("update_f32", 3000.0f, base);
    bench_update_f32("update_f32_decay", 2.0f, base);
    {
        /* a point the dT gate refuses */
        uint64_t t0, t1;
        int i;
        double y[3] = {0, 0, 0};
        imucal_est_clear(st64);
        imucal_est_add(&cfg, st64, 25.0, y, 1);
        t0 = mps2_ticks();
        for (i = 0; i < N_UPDATE; i++)
            sink += imucal_est_add(&cfg, st64, 25.5, y, 1);
        t1 = mps2_ticks();
        report("update_f64_gated_out", t1 - t0 - base, N_UPDATE);
    }
    /* a realistic state for the fits: 90 points across -20 .. 85 */
    imucal_est_clear(st64);
    {
        int i;
        for (i = 0; i < 90; i++) {
            double t = -20.0 + 105.0 * i / 89.0, y[3];
            y[0] = 0.01 * t + 0.3;
            y[1] = -0.02 * t;
            y[2] = 0.5 + 0.001 * t;
            imucal_est_add(&cfg, st64, t, y, 0);
        }
    }
    bench_fit("fit_weighted", &cfg, IMUCAL_MODEL_WEIGHTED);
    bench_fit("fit_ols", &cfg, IMUCAL_MODEL_OLS);
    bench_fit("fit_hinge", &cfg, IMUCAL_MODEL_HINGE);
    bench_board(&cfg);
    mps2_puts("done\n");
    for (;;) {
    }
}
