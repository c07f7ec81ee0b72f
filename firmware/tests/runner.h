/* A minimal test runner: each test file exports register_*(), checks count
 * failures with their file and line, and main prints the closing line
 * "N passed, N failed" that CI reads. */
#ifndef IMUCAL_TEST_RUNNER_H
#define IMUCAL_TEST_RUNNER_H

#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>

typedef void (*test_fn)(void);
void test_register(const char *name, test_fn fn);
void test_fail(const char *file, int line, const char *what);
extern const char *g_vectors_dir;

#define CHECK(cond)                                                 \
    do {                                                            \
        if (!(cond))                                                \
            test_fail(__FILE__, __LINE__, #cond);                   \
    } while (0)
#define CHECK_EQ_U(a, b)                                                              \
    do {                                                                              \
        unsigned long long a_ = (unsigned long long)(a), b_ = (unsigned long long)(b); \
        if (a_ != b_) {                                                               \
            char m_[160];                                                             \
            snprintf(m_, sizeof m_, "%s == %s (%llu != %llu)", #a, #b, a_, b_);        \
            test_fail(__FILE__, __LINE__, m_);                                        \
        }                                                                             \
    } while (0)
#define CHECK_MEM(a, b, n) CHECK(memcmp((a), (b), (n)) == 0)

void register_crc(void);
void register_framing(void);
void register_sha(void);
void register_nvm(void);
void register_estimator(void);
void register_uds(void);
void register_field(void);
void register_selftest(void);
void register_f4_flash(void);
void register_can(void);
void register_uart_link(void);
void register_hal_selftest(void);
void register_ring(void);

#endif
