/* Access to the JSON files under firmware_protocol/vectors for the C tests. */
#ifndef IMUCAL_TEST_VECTORS_H
#define IMUCAL_TEST_VECTORS_H

#include <stddef.h>
#include <stdint.h>

#include "json.h"

/* The parsed file (cached for the run); aborts the run if it is missing. */
const json_value *vec_file(const char *name);
/* The vector of that name in a file, or NULL. */
const json_value *vec_named(const char *file, const char *name);
/* Decode a hex string field into a malloc'd buffer; *len its size. */
uint8_t *vec_hex(const json_value *obj, const char *key, size_t *len);
/* A number field ("nan" allowed). */
double vec_num(const json_value *v);
double vec_num_key(const json_value *obj, const char *key);
void vec_free_all(void);

#endif
