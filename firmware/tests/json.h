/* A small JSON reader for the test runner only (it may use libc; the core
 * may not). Parses a whole document into a tree; numbers go through strtod,
 * which is correctly rounded in glibc, so the vector files' floats come
 * back bit for bit. */
#ifndef IMUCAL_TEST_JSON_H
#define IMUCAL_TEST_JSON_H

#include <stddef.h>

typedef enum { JSON_NULL, JSON_BOOL, JSON_NUMBER, JSON_STRING, JSON_ARRAY, JSON_OBJECT } json_type;

typedef struct json_value {
    json_type type;
    double number;        /* JSON_NUMBER, JSON_BOOL (0/1) */
    char *string;         /* JSON_STRING (NUL terminated, UTF-8) */
    size_t length;        /* items of an array / object, bytes of a string */
    struct json_value *items;
    char **keys;          /* JSON_OBJECT */
} json_value;

/* NULL on error, with a message (line and column) in err. */
json_value *json_parse(const char *text, char *err, size_t errlen);
json_value *json_load(const char *path, char *err, size_t errlen);
void json_free(json_value *v);
const json_value *json_get(const json_value *obj, const char *key);
const json_value *json_at(const json_value *arr, size_t i);

#endif
