#include "imucal/sha256.h"

#include <string.h>

static const uint32_t K[64] = {
    0x428a2f98u, 0x71374491u, 0xb5c0fbcfu, 0xe9b5dba5u, 0x3956c25bu, 0x59f111f1u, 0x923f82a4u,
    0xab1c5ed5u, 0xd807aa98u, 0x12835b01u, 0x243185beu, 0x550c7dc3u, 0x72be5d74u, 0x80deb1feu,
    0x9bdc06a7u, 0xc19bf174u, 0xe49b69c1u, 0xefbe4786u, 0x0fc19dc6u, 0x240ca1ccu, 0x2de92c6fu,
    0x4a7484aau, 0x5cb0a9dcu, 0x76f988dau, 0x983e5152u, 0xa831c66du, 0xb00327c8u, 0xbf597fc7u,
    0xc6e00bf3u, 0xd5a79147u, 0x06ca6351u, 0x14292967u, 0x27b70a85u, 0x2e1b2138u, 0x4d2c6dfcu,
    0x53380d13u, 0x650a7354u, 0x766a0abbu, 0x81c2c92eu, 0x92722c85u, 0xa2bfe8a1u, 0xa81a664bu,
    0xc24b8b70u, 0xc76c51a3u, 0xd192e819u, 0xd6990624u, 0xf40e3585u, 0x106aa070u, 0x19a4c116u,
    0x1e376c08u, 0x2748774cu, 0x34b0bcb5u, 0x391c0cb3u, 0x4ed8aa4au, 0x5b9cca4fu, 0x682e6ff3u,
    0x748f82eeu, 0x78a5636fu, 0x84c87814u, 0x8cc70208u, 0x90befffau, 0xa4506cebu, 0xbef9a3f7u,
    0xc67178f2u,
};

#define ROR(x, n) (((x) >> (n)) | ((x) << (32u - (n))))

static void compress(uint32_t h[8], const uint8_t *p)
{
    uint32_t w[16];
    uint32_t a, b, c, d, e, f, g, hh;
    unsigned i;
    for (i = 0; i < 16u; i++)
        w[i] = ((uint32_t)p[4u * i] << 24) | ((uint32_t)p[4u * i + 1u] << 16) |
               ((uint32_t)p[4u * i + 2u] << 8) | (uint32_t)p[4u * i + 3u];
    a = h[0]; b = h[1]; c = h[2]; d = h[3]; e = h[4]; f = h[5]; g = h[6]; hh = h[7];
    for (i = 0; i < 64u; i++) {
        uint32_t t1, t2, wi;
        if (i < 16u) {
            wi = w[i];
        } else {
            uint32_t w15 = w[(i + 1u) & 15u], w2 = w[(i + 14u) & 15u];
            uint32_t s0 = ROR(w15, 7u) ^ ROR(w15, 18u) ^ (w15 >> 3);
            uint32_t s1 = ROR(w2, 17u) ^ ROR(w2, 19u) ^ (w2 >> 10);
            wi = w[i & 15u] = w[i & 15u] + s0 + w[(i + 9u) & 15u] + s1;
        }
        t1 = hh + (ROR(e, 6u) ^ ROR(e, 11u) ^ ROR(e, 25u)) + ((e & f) ^ (~e & g)) + K[i] + wi;
        t2 = (ROR(a, 2u) ^ ROR(a, 13u) ^ ROR(a, 22u)) + ((a & b) ^ (a & c) ^ (b & c));
        hh = g; g = f; f = e; e = d + t1; d = c; c = b; b = a; a = t1 + t2;
    }
    h[0] += a; h[1] += b; h[2] += c; h[3] += d; h[4] += e; h[5] += f; h[6] += g; h[7] += hh;
}

void imucal_sha256_init(imucal_sha256_t *c)
{
    static const uint32_t iv[8] = {0x6a09e667u, 0xbb67ae85u, 0x3c6ef372u, 0xa54ff53au,
                                   0x510e527fu, 0x9b05688cu, 0x1f83d9abu, 0x5be0cd19u};
    memcpy(c->h, iv, sizeof iv);
    c->total = 0;
    c->fill = 0;
}

void imucal_sha256_update(imucal_sha256_t *c, const uint8_t *data, size_t len)
{
    c->total += len;
    while (len > 0) {
        size_t take = IMUCAL_SHA256_BLOCK - c->fill;
        if (take > len)
            take = len;
        memcpy(c->block + c->fill, data, take);
        c->fill += (uint32_t)take;
        data += take;
        len -= take;
        if (c->fill == IMUCAL_SHA256_BLOCK) {
            compress(c->h, c->block);
            c->fill = 0;
        }
    }
}

void imucal_sha256_final(imucal_sha256_t *c, uint8_t out[IMUCAL_SHA256_LEN])
{
    uint64_t bits = c->total * 8u;
    unsigned i;
    c->block[c->fill++] = 0x80u;
    if (c->fill > 56u) {
        memset(c->block + c->fill, 0, IMUCAL_SHA256_BLOCK - c->fill);
        compress(c->h, c->block);
        c->fill = 0;
    }
    memset(c->block + c->fill, 0, 56u - c->fill);
    for (i = 0; i < 8u; i++)
        c->block[56u + i] = (uint8_t)(bits >> (56u - 8u * i));
    compress(c->h, c->block);
    for (i = 0; i < 8u; i++) {
        out[4u * i] = (uint8_t)(c->h[i] >> 24);
        out[4u * i + 1u] = (uint8_t)(c->h[i] >> 16);
        out[4u * i + 2u] = (uint8_t)(c->h[i] >> 8);
        out[4u * i + 3u] = (uint8_t)c->h[i];
    }
}

void imucal_sha256(const uint8_t *data, size_t len, uint8_t out[IMUCAL_SHA256_LEN])
{
    imucal_sha256_t c;
    imucal_sha256_init(&c);
    imucal_sha256_update(&c, data, len);
    imucal_sha256_final(&c, out);
}
