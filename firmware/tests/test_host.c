#include "test_host.h"

#include <string.h>

int test_host_init(imucal_host_t *h, const char *uid, const char *serial, uint16_t node_id,
                   const uint8_t *slot_a, const uint8_t *slot_b, uint64_t now_us)
{
    imucal_host_identity_t id;
    uint8_t secret[32];
    size_t n = strlen(serial);
    memset(&id, 0, sizeof id);
    memcpy(id.uid, uid, 12);
    memcpy(id.serial, serial, n < sizeof id.serial ? n : sizeof id.serial);
    id.node_id = node_id;
    id.gyro_lsb = 1.0 / 131.0;
    id.accel_lsb = 1.0 / 16384.0;
    id.temp_lsb = 0.01;
    id.max_rate = 1000;
    memset(secret, 0x5A, sizeof secret);
    return imucal_host_init(h, &id, secret, sizeof secret, slot_a, slot_b, 0, 1, now_us, now_us);
}
