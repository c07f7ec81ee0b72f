#include <math.h>
#include <stdlib.h>

#include "imucal/fmath.h"
#include "imucal/nvm.h"
#include "imucal/status.h"
#include "imucal_host.h"
#include "runner.h"
#include "test_host.h"
#include "vectors.h"

static uint8_t *record(size_t *n, uint8_t uid[12])
{
    const json_value *v = vec_named("nvm_record.json", "record_10x");
    size_t nu;
    uint8_t *u = vec_hex(v, "uid", &nu);
    memcpy(uid, u, 12);
    free(u);
    return vec_hex(v, "record", n);
}

static void test_record_vector(void)
{
    const json_value *v = vec_named("nvm_record.json", "record_10x");
    const json_value *h = json_get(v, "header");
    uint8_t uid[12];
    size_t n, i;
    uint8_t *rec = record(&n, uid);
    imucal_nvm_header_t hdr;
    double st[35];
    CHECK_EQ_U(n, IMUCAL_RECORD_SIZE);
    CHECK_EQ_U(imucal_nvm_check(rec, n, uid), IMUCAL_NVM_VALID);
    CHECK_EQ_U(imucal_nvm_record_crc(rec), vec_num_key(v, "crc32"));
    imucal_nvm_header(rec, &hdr);
    CHECK_EQ_U(hdr.sequence, vec_num_key(h, "sequence"));
    CHECK_EQ_U(hdr.model, vec_num_key(h, "model"));
    CHECK_EQ_U(hdr.flags, vec_num_key(h, "flags"));
    CHECK_EQ_U(hdr.cal_time, vec_num_key(h, "cal_time"));
    CHECK((double)hdr.decay == vec_num_key(h, "decay"));
    CHECK((double)hdr.t_min == vec_num_key(h, "t_min"));
    CHECK((double)hdr.t_max == vec_num_key(h, "t_max"));
    CHECK((double)hdr.n_cap == vec_num_key(h, "n_cap"));
    imucal_nvm_state(rec, 0, st);
    for (i = 0; i < 35; i++)
        CHECK(st[i] == vec_num(json_at(json_get(v, "gyro_state"), i)));
    imucal_nvm_state(rec, 1, st);
    for (i = 0; i < 35; i++)
        CHECK(st[i] == vec_num(json_at(json_get(v, "accel_state"), i)));
    /* sealing recomputes the same CRC */
    rec[644] ^= 0xFF;
    CHECK_EQ_U(imucal_nvm_check(rec, n, uid), IMUCAL_NVM_BAD_CRC);
    imucal_nvm_seal(rec);
    CHECK_EQ_U(imucal_nvm_check(rec, n, uid), IMUCAL_NVM_VALID);
    free(rec);
}

static void put_f64(uint8_t *p, double v)
{
    imucal_put_f64(p, v);
}

static void test_validity_rules(void)
{
    uint8_t uid[12], other[12];
    size_t n;
    uint8_t *rec = record(&n, uid);
    uint8_t buf[IMUCAL_RECORD_SIZE];
    memcpy(other, uid, 12);
    other[0] ^= 1u;
    CHECK_EQ_U(imucal_nvm_check(rec, n - 1u, uid), IMUCAL_NVM_BAD_LENGTH);
    memset(buf, 0xFF, sizeof buf);
    CHECK_EQ_U(imucal_nvm_check(buf, sizeof buf, uid), IMUCAL_NVM_ERASED);
#define MUTATE(stmt, want)                                        \
    do {                                                          \
        memcpy(buf, rec, sizeof buf);                             \
        stmt;                                                     \
        imucal_nvm_seal(buf);                                     \
        CHECK_EQ_U(imucal_nvm_check(buf, sizeof buf, uid), want); \
    } while (0)
    MUTATE(buf[0] = 'X', IMUCAL_NVM_BAD_MAGIC);
    MUTATE(buf[4] = 2, IMUCAL_NVM_BAD_LAYOUT);
    MUTATE(buf[6] = 0x74, IMUCAL_NVM_BAD_LENGTH);
    MUTATE(buf[12] ^= 1u, IMUCAL_NVM_BAD_UID);
    MUTATE(buf[68 + 2] = 0x80, IMUCAL_NVM_BAD_STATION_ID);
    MUTATE((buf[68 + 1] = 0, buf[68 + 3] = 'A'), IMUCAL_NVM_BAD_STATION_ID); /* NUL inside */
    MUTATE(buf[68 + 5] = 0x01, IMUCAL_NVM_VALID); /* control characters are ASCII */
    MUTATE(imucal_put_f32(buf + 28, (float)NAN), IMUCAL_NVM_BAD_VALUES);
    MUTATE(imucal_put_f32(buf + 56, (float)INFINITY), IMUCAL_NVM_BAD_VALUES);
    MUTATE(put_f64(buf + 84 + 8 * 3, INFINITY), IMUCAL_NVM_BAD_VALUES);
    MUTATE(put_f64(buf + 364 + 8 * 34, NAN), IMUCAL_NVM_VALID); /* t_last may be NaN */
    MUTATE(put_f64(buf + 364 + 8 * 34, -INFINITY), IMUCAL_NVM_BAD_VALUES);
    MUTATE(imucal_put_f32(buf + 48, 30.0f), IMUCAL_NVM_BAD_VALUES); /* t_min > t_max */
    CHECK_EQ_U(imucal_nvm_check(rec, n, other), IMUCAL_NVM_BAD_UID);
    CHECK_EQ_U(imucal_nvm_check(rec, n, NULL), IMUCAL_NVM_VALID);
#undef MUTATE
    free(rec);
}

static void test_serial_arithmetic(void)
{
    CHECK(imucal_seq_newer(8, 7));
    CHECK(!imucal_seq_newer(7, 8));
    CHECK(!imucal_seq_newer(7, 7));
    CHECK(imucal_seq_newer(0, 0xFFFFFFFFu)); /* wrap */
    CHECK(imucal_seq_newer(0x7FFFFFFFu, 0));
    CHECK(!imucal_seq_newer(0x80000000u, 0)); /* 2^31 apart: neither */
    CHECK(!imucal_seq_newer(0, 0x80000000u));
    CHECK_EQ_U(imucal_nvm_select(1, 5, 1, 6), 1);
    CHECK_EQ_U(imucal_nvm_select(1, 6, 1, 5), 0);
    CHECK_EQ_U(imucal_nvm_select(1, 5, 1, 5), 0);
    CHECK_EQ_U(imucal_nvm_select(1, 0, 1, 0x80000000u), 0);
    CHECK_EQ_U(imucal_nvm_select(1, 0xFFFFFFFFu, 1, 0), 1);
    CHECK_EQ_U(imucal_nvm_select(0, 0, 1, 3), 1);
    CHECK_EQ_U(imucal_nvm_select(0, 0, 0, 0), IMUCAL_NO_SLOT);
}

static imucal_host_t host;

static void init_host(const uint8_t uid[12], const uint8_t *slot_a, const uint8_t *slot_b)
{
    CHECK_EQ_U(test_host_init(&host, (const char *)uid, "SN-TEST", 0, slot_a, slot_b, 0),
               IMUCAL_OK);
}

/* A power loss at every byte of a commit leaves the old slot in force. */
static void test_torn_commit(void)
{
    uint8_t uid[12];
    size_t n;
    uint8_t *old = record(&n, uid);
    uint8_t new_rec[IMUCAL_RECORD_SIZE], slot[IMUCAL_RECORD_SIZE];
    uint32_t k;
    memcpy(new_rec, old, sizeof new_rec);
    imucal_put_u32(new_rec + 8, 8); /* sequence 7 -> 8 */
    imucal_nvm_seal(new_rec);
    for (k = 0; k <= IMUCAL_RECORD_SIZE; k++) {
        int rc;
        init_host(uid, old, NULL);
        CHECK_EQ_U(host.board.active_slot, 0);
        if (k < IMUCAL_RECORD_SIZE)
            imucal_host_arm_fault(&host, IMUCAL_HOST_FAULT_POWER, k, 1);
        rc = imucal_nvm_commit(&host.board.flash, 1, new_rec, NULL, NULL);
        CHECK_EQ_U(rc, k < IMUCAL_RECORD_SIZE ? IMUCAL_EPOWER : IMUCAL_OK);
        CHECK_EQ_U(imucal_host_write_count(&host), 1);
        imucal_host_read_slot(&host, 1, slot);
        {
            int valid = imucal_nvm_check(slot, sizeof slot, uid) == IMUCAL_NVM_VALID;
            CHECK_EQ_U(valid, k == IMUCAL_RECORD_SIZE);
            imucal_host_power_cycle(&host, 1000, 1000);
            CHECK_EQ_U(host.board.active_slot, k == IMUCAL_RECORD_SIZE ? 1 : 0);
        }
    }
    free(old);
}

static void test_write_counter(void)
{
    uint8_t uid[12];
    size_t n;
    uint8_t *rec = record(&n, uid);
    uint32_t i, count;
    init_host(uid, NULL, NULL);
    CHECK_EQ_U(imucal_host_write_count(&host), 0);
    /* more commits than the counter log holds words: it wraps its log */
    for (i = 1; i <= 3u * IMUCAL_HOST_COUNTER_LEN / 4u + 5u; i++) {
        CHECK_EQ_U(imucal_nvm_commit(&host.board.flash, i % 2u, rec, NULL, NULL), IMUCAL_OK);
        CHECK_EQ_U(imucal_nvm_write_count(&host.board.flash, &count), IMUCAL_OK);
        CHECK_EQ_U(count, i);
    }
    CHECK_EQ_U(imucal_nvm_set_write_count(&host.board.flash, 41), IMUCAL_OK);
    CHECK_EQ_U(imucal_host_write_count(&host), 41);
    free(rec);
}

/* Issue 21 item 9: boot checks its second read of the chosen slot. A HAL
 * whose reads fail after the slot checks leaves the board uncalibrated (it
 * used to run whatever the buffer held: the other slot's bytes). */
static imucal_hal_t flaky_hal;
static uint32_t reads_left;

static int flaky_read(void *ctx, uint32_t addr, uint8_t *buf, size_t len)
{
    if (reads_left == 0)
        return IMUCAL_EFLASH;
    reads_left--;
    return host.hal.flash_read(ctx, addr, buf, len);
}

static void test_boot_checks_its_reread(void)
{
    static imucal_board_t board;
    uint8_t uid[12], other[IMUCAL_RECORD_SIZE];
    size_t n;
    uint8_t *rec = record(&n, uid);
    memcpy(other, rec, sizeof other);
    imucal_put_u32(other + 8, 3); /* older, valid */
    imucal_nvm_seal(other);
    init_host(uid, rec, other);
    CHECK_EQ_U(host.board.active_slot, 0);
    flaky_hal = host.hal;
    flaky_hal.flash_read = flaky_read;
    reads_left = 4; /* body + CRC of each slot: the checks pass, the re-read fails */
    CHECK_EQ_U(imucal_board_init(&board, &host.cfg, &flaky_hal, &host.layout, &host.retained,
                                 0, 0), IMUCAL_OK);
    CHECK_EQ_U(board.active_slot, IMUCAL_NO_SLOT);
    CHECK_EQ_U(board.has_comp, 0);
    reads_left = 6;
    CHECK_EQ_U(imucal_board_init(&board, &host.cfg, &flaky_hal, &host.layout, &host.retained,
                                 0, 0), IMUCAL_OK);
    CHECK_EQ_U(board.active_slot, 0);
    CHECK_EQ_U(board.active_seq, 7);
    free(rec);
}

/* Flash big enough for the largest emulated part (H7: 3 x 128 KB). */
static uint8_t part_mem[3u * 131072u];
static uint8_t part_meta[sizeof part_mem / 4u];
static const char *const PART_NAMES[] = {"plain", "F4", "G4", "H7"};

static void use_part(uint32_t part, const uint8_t *a, const uint8_t *b)
{
    CHECK_EQ_U(imucal_host_set_flash(&host, part, part_mem, imucal_host_part_flash_len(part),
                                     part_meta, sizeof part_meta, a, b, 0),
               IMUCAL_OK);
}

static void with_seq(uint8_t out[IMUCAL_RECORD_SIZE], const uint8_t *rec, uint32_t seq)
{
    memcpy(out, rec, IMUCAL_RECORD_SIZE);
    imucal_put_u32(out + 8, seq);
    imucal_nvm_seal(out);
}

/* The brownout matrix (issue 21): under each part's rules, power is lost at
 * every step of a commit (counter units, erase units, body units, the CRC
 * unit). Every torn slot is rejected (its CRC or its ECC), the old record
 * stays in force, the counter reads a sane count, and the next commit takes:
 * no board is bricked. */
static void test_brownout_matrix(void)
{
    uint8_t uid[12], a[IMUCAL_RECORD_SIZE], b[IMUCAL_RECORD_SIZE], c[IMUCAL_RECORD_SIZE];
    uint8_t slot[IMUCAL_RECORD_SIZE];
    size_t n;
    uint8_t *rec = record(&n, uid);
    uint32_t part;
    with_seq(a, rec, 7);
    with_seq(b, rec, 6);
    with_seq(c, rec, 8);
    for (part = IMUCAL_HOST_PART_PLAIN; part <= IMUCAL_HOST_PART_H7; part++) {
        uint32_t steps, k, bricked = 0, torn_valid = 0;
        init_host(uid, NULL, NULL);
        use_part(part, a, b);
        imucal_host_arm_power_step(&host, 0xFFFFFFFFu); /* count the steps of one commit */
        CHECK_EQ_U(imucal_nvm_commit(&host.board.flash, 1, c, NULL, NULL), IMUCAL_OK);
        steps = host.flash_steps;
        CHECK(steps >= 4u);
        for (k = 0; k < steps; k++) {
            uint32_t count;
            int rc, valid_b;
            init_host(uid, NULL, NULL);
            use_part(part, a, b);
            CHECK_EQ_U(host.board.active_slot, 0); /* seq 7 in A, 6 in B */
            imucal_host_arm_power_step(&host, k);
            CHECK_EQ_U(imucal_nvm_commit(&host.board.flash, 1, c, NULL, NULL), IMUCAL_EPOWER);
            imucal_host_power_cycle(&host, 1000, 1000);
            if (host.board.active_slot != 0 || host.board.active_seq != 7)
                bricked++;
            rc = imucal_host_read_slot(&host, 1, slot);
            valid_b = rc == IMUCAL_OK && imucal_nvm_check(slot, sizeof slot, uid) == IMUCAL_NVM_VALID;
            /* B is either untouched (lost before its erase) or rejected */
            if (valid_b && memcmp(slot, b, sizeof slot) != 0)
                torn_valid++;
            CHECK_EQ_U(imucal_nvm_write_count(&host.board.flash, &count), IMUCAL_OK);
            CHECK(count <= 1u);
            /* not bricked: the next commit takes and runs after a reset */
            CHECK_EQ_U(imucal_nvm_commit(&host.board.flash, 1, c, NULL, NULL), IMUCAL_OK);
            imucal_host_power_cycle(&host, 2000, 2000);
            if (host.board.active_slot != 1 || host.board.active_seq != 8)
                bricked++;
            CHECK_EQ_U(imucal_nvm_write_count(&host.board.flash, &count), IMUCAL_OK);
            CHECK(count == 1u || count == 2u);
        }
        printf("    %s: %u steps, %u bricked, %u torn slots accepted\n", PART_NAMES[part],
               (unsigned)steps, (unsigned)bricked, (unsigned)torn_valid);
        CHECK_EQ_U(bricked, 0);
        CHECK_EQ_U(torn_valid, 0);
    }
    free(rec);
}

void register_nvm(void)
{
    test_register("nvm/record_vector", test_record_vector);
    test_register("nvm/validity_rules", test_validity_rules);
    test_register("nvm/serial_arithmetic", test_serial_arithmetic);
    test_register("nvm/torn_commit_every_byte", test_torn_commit);
    test_register("nvm/write_counter", test_write_counter);
    test_register("nvm/brownout_matrix_f4_g4_h7", test_brownout_matrix);
    test_register("nvm/boot_checks_its_reread", test_boot_checks_its_reread);
}
