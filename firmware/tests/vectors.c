#include "vectors.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "runner.h"

#define MAX_FILES 32

static struct {
    char name[64];
    json_value *doc;
} cache[MAX_FILES];
static int n_cached;

const json_value *vec_file(const char *name)
{
    char path[1024], err[256];
    int i;
    for (i = 0; i < n_cached; i++)
        if (!strcmp(cache[i].name, name))
            return cache[i].doc;
    snprintf(path, sizeof path, "%s/%s", g_vectors_dir, name);
    if (n_cached == MAX_FILES) {
        fprintf(stderr, "too many vector files\n");
        exit(2);
    }
    cache[n_cached].doc = json_load(path, err, sizeof err);
    if (!cache[n_cached].doc) {
        fprintf(stderr, "%s\n", err);
        exit(2);
    }
    snprintf(cache[n_cached].name, sizeof cache[n_cached].name, "%s", name);
    return cache[n_cached++].doc;
}

const json_value *vec_named(const char *file, const char *name)
{
    const json_value *vs = json_get(vec_file(file), "vectors");
    size_t i;
    for (i = 0; vs && i < vs->length; i++) {
        const json_value *n = json_get(&vs->items[i], "name");
        if (n && n->type == JSON_STRING && !strcmp(n->string, name))
            return &vs->items[i];
    }
    fprintf(stderr, "%s: no vector named %s\n", file, name);
    return NULL;
}

uint8_t *vec_hex(const json_value *obj, const char *key, size_t *len)
{
    const json_value *v = json_get(obj, key);
    uint8_t *out;
    size_t i;
    if (!v || v->type != JSON_STRING || v->length % 2u) {
        fprintf(stderr, "vector field %s is not a hex string\n", key);
        exit(2);
    }
    *len = v->length / 2u;
    out = malloc(*len + 1u);
    for (i = 0; i < *len; i++) {
        unsigned b;
        if (sscanf(v->string + 2u * i, "%2x", &b) != 1) {
            fprintf(stderr, "vector field %s: bad hex\n", key);
            exit(2);
        }
        out[i] = (uint8_t)b;
    }
    return out;
}

double vec_num(const json_value *v)
{
    if (v && v->type == JSON_STRING && !strcmp(v->string, "nan"))
        return NAN;
    if (v && v->type == JSON_BOOL)
        return v->number;
    if (!v || v->type != JSON_NUMBER) {
        fprintf(stderr, "vector value is not a number\n");
        exit(2);
    }
    return v->number;
}

double vec_num_key(const json_value *obj, const char *key)
{
    return vec_num(json_get(obj, key));
}

void vec_free_all(void)
{
    int i;
    for (i = 0; i < n_cached; i++)
        json_free(cache[i].doc);
    n_cached = 0;
}
