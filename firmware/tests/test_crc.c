#include <stdlib.h>

#include "imucal/crc.h"
#include "runner.h"
#include "vectors.h"

static void test_crc_vectors(void)
{
    const json_value *vs = json_get(vec_file("crc.json"), "vectors");
    size_t i;
    CHECK(vs && vs->length >= 5);
    for (i = 0; vs && i < vs->length; i++) {
        const json_value *v = &vs->items[i];
        size_t n;
        uint8_t *data = vec_hex(v, "data", &n);
        const char *alg = json_get(v, "algorithm")->string;
        uint32_t want = (uint32_t)vec_num_key(v, "crc");
        if (!strcmp(alg, "crc16_ccitt_false")) {
            CHECK_EQ_U(imucal_crc16(IMUCAL_CRC16_INIT, data, n), want);
        } else {
            CHECK_EQ_U(imucal_crc32(data, n), want);
        }
        free(data);
    }
}

static void test_crc_pieces(void)
{
    /* continuing over pieces equals one pass; payload || CRC_BE gives 0 */
    const uint8_t msg[] = "123456789";
    uint16_t a = imucal_crc16(IMUCAL_CRC16_INIT, msg, 4);
    uint16_t whole = imucal_crc16(IMUCAL_CRC16_INIT, msg, 9);
    uint8_t trailer[2];
    uint32_t reg;
    CHECK_EQ_U(imucal_crc16(a, msg + 4, 5), whole);
    trailer[0] = (uint8_t)(whole >> 8);
    trailer[1] = (uint8_t)whole;
    CHECK_EQ_U(imucal_crc16(whole, trailer, 2), 0);
    reg = imucal_crc32_update(IMUCAL_CRC32_INIT, msg, 3);
    reg = imucal_crc32_update(reg, msg + 3, 6);
    CHECK_EQ_U(reg ^ 0xFFFFFFFFu, 0xCBF43926u);
}

void register_crc(void)
{
    test_register("crc/vectors", test_crc_vectors);
    test_register("crc/pieces", test_crc_pieces);
}
