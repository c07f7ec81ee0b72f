#include "runner.h"

#include <stdlib.h>

#include "vectors.h"

#define MAX_TESTS 256

const char *g_vectors_dir = "firmware_protocol/vectors";
static struct {
    const char *name;
    test_fn fn;
} tests[MAX_TESTS];
static int n_tests;
static int current_failures;

void test_register(const char *name, test_fn fn)
{
    if (n_tests == MAX_TESTS) {
        fprintf(stderr, "too many tests\n");
        exit(2);
    }
    tests[n_tests].name = name;
    tests[n_tests].fn = fn;
    n_tests++;
}

void test_fail(const char *file, int line, const char *what)
{
    current_failures++;
    if (current_failures <= 10)
        printf("    %s:%d: check failed: %s\n", file, line, what);
}

int main(int argc, char **argv)
{
    int i, passed = 0, failed = 0;
    const char *only = argc > 2 ? argv[2] : NULL;
    if (argc > 1)
        g_vectors_dir = argv[1];
    register_crc();
    register_framing();
    register_sha();
    register_nvm();
    register_estimator();
    register_uds();
    register_field();
    register_selftest();
    register_can();
    register_uart_link();
    register_hal_selftest();
    register_ring();
#ifdef F4_FLASH_SIM
    /* the F4 flash driver against its simulated register block: host builds only (the
     * block stands in for the silicon, it is not a target's peripheral) */
    register_f4_flash();
#endif
    for (i = 0; i < n_tests; i++) {
        if (only && !strstr(tests[i].name, only))
            continue;
        current_failures = 0;
        tests[i].fn();
        if (current_failures) {
            printf("FAIL %s (%d)\n", tests[i].name, current_failures);
            failed++;
        } else {
            printf("ok   %s\n", tests[i].name);
            passed++;
        }
    }
    vec_free_all();
    printf("%d passed, %d failed\n", passed, failed);
    return failed ? 1 : 0;
}
