/* The host board most C tests start from (ports/host): one identity, the
 * 32-byte secret of 0x5A, the UART link, the given slots. */
#ifndef IMUCAL_TEST_HOST_H
#define IMUCAL_TEST_HOST_H

#include <stdint.h>

#include "imucal_host.h"

/* uid: 12 bytes; serial: a NUL-terminated name (at most 16). Returns
 * imucal_host_init's code. */
int test_host_init(imucal_host_t *h, const char *uid, const char *serial, uint16_t node_id,
                   const uint8_t *slot_a, const uint8_t *slot_b, uint64_t now_us);

#endif
