#include "json.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

typedef struct {
    const char *s;
    size_t i;
    char *err;
    size_t errlen;
    int failed;
} parser;

static void fail(parser *p, const char *what)
{
    size_t line = 1, col = 1, k;
    if (p->failed)
        return;
    p->failed = 1;
    for (k = 0; k < p->i; k++) {
        if (p->s[k] == '\n') {
            line++;
            col = 1;
        } else {
            col++;
        }
    }
    snprintf(p->err, p->errlen, "json: %s at line %zu column %zu", what, line, col);
}

static void skip_ws(parser *p)
{
    while (p->s[p->i] == ' ' || p->s[p->i] == '\t' || p->s[p->i] == '\n' || p->s[p->i] == '\r')
        p->i++;
}

static int parse_value(parser *p, json_value *out);

static int hexval(char c)
{
    if (c >= '0' && c <= '9')
        return c - '0';
    if (c >= 'a' && c <= 'f')
        return c - 'a' + 10;
    if (c >= 'A' && c <= 'F')
        return c - 'A' + 10;
    return -1;
}

static char *parse_string(parser *p, size_t *len_out)
{
    size_t cap = 16, n = 0;
    char *buf;
    if (p->s[p->i] != '"') {
        fail(p, "expected a string");
        return NULL;
    }
    p->i++;
    buf = malloc(cap);
    if (!buf) {
        fail(p, "out of memory");
        return NULL;
    }
    for (;;) {
        char c = p->s[p->i];
        unsigned cp;
        if (n + 5 >= cap) {
            char *nb;
            cap *= 2;
            nb = realloc(buf, cap);
            if (!nb) {
                free(buf);
                fail(p, "out of memory");
                return NULL;
            }
            buf = nb;
        }
        if (c == '\0' || (unsigned char)c < 0x20) {
            free(buf);
            fail(p, "unterminated string");
            return NULL;
        }
        p->i++;
        if (c == '"')
            break;
        if (c != '\\') {
            buf[n++] = c;
            continue;
        }
        c = p->s[p->i++];
        switch (c) {
        case '"': buf[n++] = '"'; break;
        case '\\': buf[n++] = '\\'; break;
        case '/': buf[n++] = '/'; break;
        case 'b': buf[n++] = '\b'; break;
        case 'f': buf[n++] = '\f'; break;
        case 'n': buf[n++] = '\n'; break;
        case 'r': buf[n++] = '\r'; break;
        case 't': buf[n++] = '\t'; break;
        case 'u': {
            int k;
            cp = 0;
            for (k = 0; k < 4; k++) {
                int h = hexval(p->s[p->i++]);
                if (h < 0) {
                    free(buf);
                    fail(p, "bad \\u escape");
                    return NULL;
                }
                cp = cp * 16u + (unsigned)h;
            }
            if (cp < 0x80) {
                buf[n++] = (char)cp;
            } else if (cp < 0x800) {
                buf[n++] = (char)(0xC0 | (cp >> 6));
                buf[n++] = (char)(0x80 | (cp & 0x3F));
            } else {
                buf[n++] = (char)(0xE0 | (cp >> 12));
                buf[n++] = (char)(0x80 | ((cp >> 6) & 0x3F));
                buf[n++] = (char)(0x80 | (cp & 0x3F));
            }
            break;
        }
        default:
            free(buf);
            fail(p, "bad escape");
            return NULL;
        }
    }
    buf[n] = '\0';
    *len_out = n;
    return buf;
}

static int parse_container(parser *p, json_value *out, int object)
{
    size_t cap = 4;
    char close = object ? '}' : ']';
    out->type = object ? JSON_OBJECT : JSON_ARRAY;
    out->length = 0;
    out->items = calloc(cap, sizeof *out->items);
    out->keys = object ? calloc(cap, sizeof *out->keys) : NULL;
    if (!out->items || (object && !out->keys)) {
        fail(p, "out of memory");
        return 0;
    }
    p->i++;
    skip_ws(p);
    if (p->s[p->i] == close) {
        p->i++;
        return 1;
    }
    for (;;) {
        if (out->length == cap) {
            json_value *ni;
            cap *= 2;
            ni = realloc(out->items, cap * sizeof *ni);
            if (!ni) {
                fail(p, "out of memory");
                return 0;
            }
            out->items = ni;
            if (object) {
                char **nk = realloc(out->keys, cap * sizeof *nk);
                if (!nk) {
                    fail(p, "out of memory");
                    return 0;
                }
                out->keys = nk;
            }
        }
        memset(&out->items[out->length], 0, sizeof out->items[0]);
        skip_ws(p);
        if (object) {
            size_t klen;
            char *key = parse_string(p, &klen);
            if (!key)
                return 0;
            out->keys[out->length] = key;
            skip_ws(p);
            if (p->s[p->i] != ':') {
                out->length++;
                fail(p, "expected ':'");
                return 0;
            }
            p->i++;
        }
        out->length++;
        if (!parse_value(p, &out->items[out->length - 1]))
            return 0;
        skip_ws(p);
        if (p->s[p->i] == ',') {
            p->i++;
            continue;
        }
        if (p->s[p->i] == close) {
            p->i++;
            return 1;
        }
        fail(p, object ? "expected ',' or '}'" : "expected ',' or ']'");
        return 0;
    }
}

static int parse_value(parser *p, json_value *out)
{
    char c;
    skip_ws(p);
    c = p->s[p->i];
    memset(out, 0, sizeof *out);
    if (c == '{' || c == '[')
        return parse_container(p, out, c == '{');
    if (c == '"') {
        out->type = JSON_STRING;
        out->string = parse_string(p, &out->length);
        return out->string != NULL;
    }
    if (!strncmp(p->s + p->i, "true", 4) || !strncmp(p->s + p->i, "false", 5)) {
        out->type = JSON_BOOL;
        out->number = c == 't';
        p->i += c == 't' ? 4 : 5;
        return 1;
    }
    if (!strncmp(p->s + p->i, "null", 4)) {
        out->type = JSON_NULL;
        p->i += 4;
        return 1;
    }
    if (c == '-' || (c >= '0' && c <= '9')) {
        char *end;
        out->type = JSON_NUMBER;
        out->number = strtod(p->s + p->i, &end);
        if (end == p->s + p->i) {
            fail(p, "bad number");
            return 0;
        }
        p->i = (size_t)(end - p->s);
        return 1;
    }
    fail(p, "unexpected character");
    return 0;
}

json_value *json_parse(const char *text, char *err, size_t errlen)
{
    parser p;
    json_value *v = calloc(1, sizeof *v);
    if (!v) {
        snprintf(err, errlen, "json: out of memory");
        return NULL;
    }
    p.s = text;
    p.i = 0;
    p.err = err;
    p.errlen = errlen;
    p.failed = 0;
    if (!parse_value(&p, v)) {
        json_free(v);
        return NULL;
    }
    skip_ws(&p);
    if (p.s[p.i] != '\0') {
        fail(&p, "trailing characters");
        json_free(v);
        return NULL;
    }
    return v;
}

json_value *json_load(const char *path, char *err, size_t errlen)
{
    FILE *f = fopen(path, "rb");
    long n;
    char *buf;
    json_value *v;
    if (!f) {
        snprintf(err, errlen, "%s: cannot open", path);
        return NULL;
    }
    fseek(f, 0, SEEK_END);
    n = ftell(f);
    fseek(f, 0, SEEK_SET);
    buf = malloc((size_t)n + 1u);
    if (!buf || fread(buf, 1, (size_t)n, f) != (size_t)n) {
        fclose(f);
        free(buf);
        snprintf(err, errlen, "%s: cannot read", path);
        return NULL;
    }
    fclose(f);
    buf[n] = '\0';
    v = json_parse(buf, err, errlen);
    free(buf);
    return v;
}

static void free_inner(json_value *v)
{
    size_t i;
    if (v->type == JSON_STRING)
        free(v->string);
    if (v->type == JSON_ARRAY || v->type == JSON_OBJECT) {
        for (i = 0; i < v->length; i++) {
            free_inner(&v->items[i]);
            if (v->keys)
                free(v->keys[i]);
        }
        free(v->items);
        free(v->keys);
    }
}

void json_free(json_value *v)
{
    if (v) {
        free_inner(v);
        free(v);
    }
}

const json_value *json_get(const json_value *obj, const char *key)
{
    size_t i;
    if (!obj || obj->type != JSON_OBJECT)
        return NULL;
    for (i = 0; i < obj->length; i++)
        if (obj->keys[i] && !strcmp(obj->keys[i], key))
            return &obj->items[i];
    return NULL;
}

const json_value *json_at(const json_value *arr, size_t i)
{
    if (!arr || arr->type != JSON_ARRAY || i >= arr->length)
        return NULL;
    return &arr->items[i];
}
