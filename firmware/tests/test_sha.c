#include <stdlib.h>

#include "imucal/hmac.h"
#include "imucal/sha256.h"
#include "imucal/uds.h"
#include "runner.h"
#include "vectors.h"

static void test_sha256_vectors(void)
{
    const json_value *vs = json_get(vec_file("sha256.json"), "vectors");
    size_t i;
    CHECK(vs && vs->length == 5);
    for (i = 0; vs && i < vs->length; i++) {
        const json_value *v = &vs->items[i];
        uint8_t out[32];
        size_t nd;
        uint8_t *digest = vec_hex(v, "digest", &nd);
        if (json_get(v, "repeat")) {
            size_t nr, k, count = (size_t)vec_num_key(v, "count");
            uint8_t *rep = vec_hex(v, "repeat", &nr);
            imucal_sha256_t c;
            imucal_sha256_init(&c);
            for (k = 0; k < count; k++)
                imucal_sha256_update(&c, rep, nr);
            imucal_sha256_final(&c, out);
            free(rep);
        } else {
            size_t nm;
            uint8_t *msg = vec_hex(v, "message", &nm);
            imucal_sha256(msg, nm, out);
            /* the same in uneven pieces */
            {
                uint8_t out2[32];
                imucal_sha256_t c;
                size_t k = 0, step = 1;
                imucal_sha256_init(&c);
                while (k < nm) {
                    size_t take = nm - k < step ? nm - k : step;
                    imucal_sha256_update(&c, msg + k, take);
                    k += take;
                    step = step * 3u + 1u;
                }
                imucal_sha256_final(&c, out2);
                CHECK_MEM(out, out2, 32);
            }
            free(msg);
        }
        CHECK_EQ_U(nd, 32);
        CHECK_MEM(out, digest, 32);
        free(digest);
    }
}

static void test_hmac_vectors(void)
{
    const json_value *vs = json_get(vec_file("hmac_sha256.json"), "vectors");
    size_t i;
    CHECK(vs && vs->length == 7); /* RFC 4231 cases 1-7 */
    for (i = 0; vs && i < vs->length; i++) {
        const json_value *v = &vs->items[i];
        size_t nk, nd, nm;
        uint8_t *key = vec_hex(v, "key", &nk);
        uint8_t *data = vec_hex(v, "data", &nd);
        uint8_t *mac = vec_hex(v, "mac", &nm);
        uint8_t out[32];
        imucal_hmac_sha256(key, nk, data, nd, out);
        CHECK_EQ_U(nm, vec_num_key(v, "length"));
        CHECK_MEM(out, mac, nm);
        free(key);
        free(data);
        free(mac);
    }
}

static void test_security_key_vector(void)
{
    const json_value *v = vec_named("security_key.json", "key_10y");
    size_t ns, nu, nseed, nk, nm, nh;
    uint8_t *secret = vec_hex(v, "secret", &ns);
    uint8_t *uid = vec_hex(v, "uid", &nu);
    uint8_t *seed = vec_hex(v, "seed", &nseed);
    uint8_t *key = vec_hex(v, "key", &nk);
    uint8_t *msg = vec_hex(v, "message", &nm);
    uint8_t *mac = vec_hex(v, "hmac", &nh);
    uint8_t out[16], full[32];
    imucal_uds_key(secret, ns, uid, seed, out);
    CHECK_MEM(out, key, 16);
    imucal_hmac_sha256(secret, ns, msg, nm, full);
    CHECK_MEM(full, mac, 32);
    CHECK(imucal_ct_equal(out, key, 16));
    out[15] ^= 1u;
    CHECK(!imucal_ct_equal(out, key, 16));
    free(secret);
    free(uid);
    free(seed);
    free(key);
    free(msg);
    free(mac);
}

void register_sha(void)
{
    test_register("sha/sha256_vectors", test_sha256_vectors);
    test_register("sha/hmac_rfc4231", test_hmac_vectors);
    test_register("sha/security_key_10y", test_security_key_vector);
}
