#include "imucal/hmac.h"

#include <string.h>

void imucal_wipe(void *p, size_t len)
{
    volatile uint8_t *v = (volatile uint8_t *)p;
    while (len--)
        *v++ = 0;
}

void imucal_hmac_init(imucal_hmac_t *m, const uint8_t *key, size_t key_len)
{
    /* one block on the stack: k becomes key ^ ipad in place (this frame is
     * on the board's deepest chain, SecurityAccess; firmware/tools/stack.py) */
    uint8_t k[IMUCAL_SHA256_BLOCK];
    unsigned i;
    memset(k, 0, sizeof k);
    if (key_len > IMUCAL_SHA256_BLOCK)
        imucal_sha256(key, key_len, k);
    else if (key_len > 0)
        memcpy(k, key, key_len);
    for (i = 0; i < IMUCAL_SHA256_BLOCK; i++) {
        m->okey[i] = (uint8_t)(k[i] ^ 0x5Cu);
        k[i] = (uint8_t)(k[i] ^ 0x36u);
    }
    imucal_sha256_init(&m->inner);
    imucal_sha256_update(&m->inner, k, sizeof k);
    imucal_wipe(k, sizeof k);
}

void imucal_hmac_update(imucal_hmac_t *m, const uint8_t *data, size_t len)
{
    imucal_sha256_update(&m->inner, data, len);
}

void imucal_hmac_final(imucal_hmac_t *m, uint8_t out[IMUCAL_SHA256_LEN])
{
    uint8_t ih[IMUCAL_SHA256_LEN];
    imucal_sha256_t outer;
    imucal_sha256_final(&m->inner, ih);
    imucal_sha256_init(&outer);
    imucal_sha256_update(&outer, m->okey, sizeof m->okey);
    imucal_sha256_update(&outer, ih, sizeof ih);
    imucal_sha256_final(&outer, out);
    imucal_wipe(ih, sizeof ih);
    imucal_wipe(m, sizeof *m);
    imucal_wipe(&outer, sizeof outer);
}

void imucal_hmac_sha256(const uint8_t *key, size_t key_len, const uint8_t *data, size_t len,
                        uint8_t out[IMUCAL_SHA256_LEN])
{
    imucal_hmac_t m;
    imucal_hmac_init(&m, key, key_len);
    imucal_hmac_update(&m, data, len);
    imucal_hmac_final(&m, out);
}

int imucal_ct_equal(const uint8_t *a, const uint8_t *b, size_t len)
{
    uint8_t diff = 0;
    size_t i;
    for (i = 0; i < len; i++)
        diff |= (uint8_t)(a[i] ^ b[i]);
    return diff == 0;
}
