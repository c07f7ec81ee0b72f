#include "fp_contract_off.h"
#include "imucal/selftest.h"

#include <stdint.h>
#include <string.h>

#include "imucal/estimator.h"
#include "imucal/status.h"
#include "selftest_vector.inc"

static double dbl(uint64_t bits)
{
    double v;
    memcpy(&v, &bits, sizeof v);
    return v;
}

/* Bitwise equality (NaN payloads and signed zeros included). */
static int same(double v, uint64_t bits)
{
    uint64_t u;
    memcpy(&u, &v, sizeof u);
    return u == bits;
}

/* Ten points into a state equal to the vector's, bit for bit? The state
 * lives only in this frame, not alongside the fit's (stack.py's chain). */
static unsigned state_mismatches(const imucal_est_config_t *cfg)
{
    double state[IMUCAL_STATE_LEN];
    unsigned i, k, bad = 0;
    imucal_est_clear(state);
    for (i = 0; i < SELFTEST_POINTS; i++) {
        double y[3];
        for (k = 0; k < 3u; k++)
            y[k] = dbl(selftest_points[i][k + 1u]);
        (void)imucal_est_add(cfg, state, dbl(selftest_points[i][0]), y, 1);
    }
    for (i = 0; i < IMUCAL_STATE_LEN; i++)
        bad += !same(state[i], selftest_state.bits[i]);
    return bad;
}

int imucal_numerics_selftest(void)
{
    imucal_est_config_t cfg;
    imucal_fit_t fit;
    double corr[3];
    unsigned i, k, bad;
    imucal_est_config_default(&cfg);
    if (state_mismatches(&cfg) != 0)
        return IMUCAL_EFORMAT;
    /* The computed state equals the vector's bit for bit, so fitting the
     * compiled-in copy is fitting the computed one. */
    if (imucal_est_fit(&cfg, selftest_state.value, IMUCAL_MODEL_WEIGHTED, &fit) != IMUCAL_OK)
        return IMUCAL_EFORMAT;
    bad = 0;
    for (i = 0; i < 2u; i++)
        for (k = 0; k < 3u; k++) {
            bad += !same(fit.piece[i].slope[k], selftest_fit[6u * i + k]);
            bad += !same(fit.piece[i].intercept_ref[k], selftest_fit[6u * i + 3u + k]);
        }
    for (i = 0; i < 2u; i++) {
        if (!imucal_fit_correction(&fit, dbl(selftest_correct_at[i]), corr))
            return IMUCAL_EFORMAT;
        for (k = 0; k < 3u; k++)
            bad += !same(corr[k], selftest_correction[3u * i + k]);
    }
    return bad ? IMUCAL_EFORMAT : IMUCAL_OK;
}
