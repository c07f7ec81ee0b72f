#include "fp_contract_off.h"
#include "imucal/estimator.h"

#include <stddef.h>

#include "imucal/fmath.h"
#include "imucal/status.h"

#define IMUCAL_REAL double
#define IMUCAL_UPDATE_FN update_f64
#include "estimator_update.inc"
#undef IMUCAL_REAL
#undef IMUCAL_UPDATE_FN

void imucal_est_config_default(imucal_est_config_t *cfg)
{
    cfg->breakpoint = 25.0;
    cfg->t_ref = 25.0;
    cfg->min_dt = 1.0;
    cfg->n_cap = 3000.0;
    cfg->decay = 0.9;
    cfg->min_spread = 2.0;
    cfg->centred = 1;
}

int imucal_est_config_check(const imucal_est_config_t *cfg)
{
    if (!imucal_isfinite(cfg->breakpoint) || !imucal_isfinite(cfg->t_ref) ||
        !imucal_isfinite(cfg->min_dt) || !imucal_isfinite(cfg->min_spread) ||
        !imucal_isfinite(cfg->decay))
        return IMUCAL_EINVAL;
    if (cfg->min_dt < 0.0 || cfg->min_spread < 0.0)
        return IMUCAL_EINVAL;
    if (!(cfg->decay > 0.0 && cfg->decay <= 1.0))
        return IMUCAL_EINVAL;
    if (imucal_isnan(cfg->n_cap) || cfg->n_cap <= 0.0)
        return IMUCAL_EINVAL;
    return IMUCAL_OK;
}

void imucal_est_clear(double state[IMUCAL_STATE_LEN])
{
    unsigned i;
    for (i = 0; i < IMUCAL_T_LAST; i++)
        state[i] = 0.0;
    state[IMUCAL_T_LAST] = imucal_nan();
}

int imucal_est_state_check(const double state[IMUCAL_STATE_LEN])
{
    unsigned i;
    for (i = 0; i < IMUCAL_T_LAST; i++)
        if (!imucal_isfinite(state[i]))
            return IMUCAL_EINVAL;
    if (state[IMUCAL_N] < 0.0 || state[IMUCAL_PIECE_LEN + IMUCAL_N] < 0.0)
        return IMUCAL_EINVAL;
    if (!imucal_isfinite(state[IMUCAL_T_LAST]) && !imucal_isnan(state[IMUCAL_T_LAST]))
        return IMUCAL_EINVAL;
    return IMUCAL_OK;
}

static double x_origin(const imucal_est_config_t *cfg)
{
    return cfg->centred ? cfg->t_ref : 0.0;
}

int imucal_est_add(const imucal_est_config_t *cfg, double state[IMUCAL_STATE_LEN], double t,
                   const double y[3], int gate)
{
    if (!imucal_isfinite(t) || !imucal_isfinite(y[0]) || !imucal_isfinite(y[1]) ||
        !imucal_isfinite(y[2]))
        return IMUCAL_EINVAL;
    return update_f64(state, t, y, x_origin(cfg), cfg->breakpoint, cfg->min_dt, cfg->n_cap,
                      cfg->decay, gate);
}

/* One piece's sums, named as in the reference's _solve; read in place from
 * the state (no copy: the fit's stack frame is part of the board's worst
 * case, firmware/tools/stack.py). */
#define P_N(p) ((p)[IMUCAL_N])
#define P_S1(p) ((p)[IMUCAL_SX])
#define P_S2(p) ((p)[IMUCAL_SX2])
#define P_S3(p) ((p)[IMUCAL_SX3])
#define P_S4(p) ((p)[IMUCAL_SX4])
#define P_SY(p, a) ((p)[IMUCAL_SY + (a)])
#define P_SXY(p, a) ((p)[IMUCAL_SXY + (a)])
#define P_SX2Y(p, a) ((p)[IMUCAL_SX2Y + (a)])
#define P_SX3Y(p, a) ((p)[IMUCAL_SX3Y + (a)])

/* What piece_ols found: the spread test passed (the weighted fit's
 * solvability), and the OLS denominator is positive too. */
#define PIECE_BASE_OK 1u
#define PIECE_OLS_OK 2u

static void set_nan3(double v[3])
{
    v[0] = v[1] = v[2] = imucal_nan();
}

/* D = sum_{i<j} w_i w_j (xj - xi)^4; D <= 0 only from rounding */
static double piece_d(const double *q)
{
    return P_N(q) * P_S4(q) - 4.0 * P_S1(q) * P_S3(q) + 3.0 * P_S2(q) * P_S2(q);
}

/* n, spread and the piece's own OLS line into pf (NaN when OLS is not
 * solvable); returns PIECE_BASE_OK | PIECE_OLS_OK as they hold. Every model
 * starts from this: the weighted fit overwrites the line, the hinge keeps it
 * for a piece it cannot join. */
static unsigned piece_ols(const imucal_est_config_t *cfg, const double *q, double origin,
                          imucal_piece_fit_t *pf)
{
    double d = piece_d(q), den;
    unsigned ok = 0, a;
    /* v1.1: s = (2D / (N (N - 1)))^(1/4), the quartic mean over the
     * N (N - 1) / 2 distinct pairs; defined for N >= 2, 0 below. */
    int ok_d = P_N(q) >= 2.0 && d > 0.0;
    pf->n = P_N(q);
    pf->spread = ok_d ? imucal_sqrt(imucal_sqrt(2.0 * d / (P_N(q) * (P_N(q) - 1.0)))) : 0.0;
    if (ok_d && pf->spread >= cfg->min_spread)
        ok |= PIECE_BASE_OK;
    den = P_N(q) * P_S2(q) - P_S1(q) * P_S1(q);
    if ((ok & PIECE_BASE_OK) && den > 0.0)
        ok |= PIECE_OLS_OK;
    for (a = 0; a < 3u; a++) {
        if (ok & PIECE_OLS_OK) {
            double sl = (P_N(q) * P_SXY(q, a) - P_S1(q) * P_SY(q, a)) / den;
            double icx = (P_SY(q, a) - sl * P_S1(q)) / P_N(q);
            pf->slope[a] = sl;
            pf->intercept_ref[a] = icx;
            pf->intercept0[a] = icx - sl * origin;
        } else {
            pf->slope[a] = pf->intercept0[a] = pf->intercept_ref[a] = imucal_nan();
        }
    }
    return ok;
}

/* Seed eq. 7/13 on one piece whose spread test passed. */
static void piece_weighted(const double *q, double origin, imucal_piece_fit_t *pf)
{
    double d = piece_d(q);
    unsigned a;
    for (a = 0; a < 3u; a++) {
        double sl = (P_N(q) * P_SX3Y(q, a) - 3.0 * P_S1(q) * P_SX2Y(q, a) +
                     3.0 * P_S2(q) * P_SXY(q, a) - P_S3(q) * P_SY(q, a)) / d;
        double icx = (P_S4(q) * P_SY(q, a) - 3.0 * P_S3(q) * P_SXY(q, a) +
                      3.0 * P_S2(q) * P_SX2Y(q, a) - P_S1(q) * P_SX3Y(q, a)) / d;
        pf->slope[a] = sl;
        pf->intercept_ref[a] = icx;
        pf->intercept0[a] = icx - sl * origin;
    }
}

/* Continuous hinge at the breakpoint (reference _hinge), both pieces OLS-
 * solvable: a joint 3-unknown solve per axis; returns 0 (fit untouched)
 * when the joint system is singular. */
static int hinge_joint(const imucal_est_config_t *cfg, const double *state, double origin,
                       imucal_fit_t *fit)
{
    const double *q0 = state, *q1 = state + IMUCAL_PIECE_LEN;
    double delta = cfg->breakpoint - origin;
    double su0 = P_S1(q0) - delta * P_N(q0);
    double su1 = P_S1(q1) - delta * P_N(q1);
    double su20 = P_S2(q0) - 2.0 * delta * P_S1(q0) + delta * delta * P_N(q0);
    double su21 = P_S2(q1) - 2.0 * delta * P_S1(q1) + delta * delta * P_N(q1);
    double kk = (P_N(q0) - su0 * su0 / su20) + (P_N(q1) - su1 * su1 / su21);
    unsigned a;
    if (!(kk > 0.0))
        return 0;
    for (a = 0; a < 3u; a++) {
        double suy0 = P_SXY(q0, a) - delta * P_SY(q0, a);
        double suy1 = P_SXY(q1, a) - delta * P_SY(q1, a);
        double rhs = (P_SY(q0, a) + P_SY(q1, a)) - su0 * suy0 / su20 - su1 * suy1 / su21;
        double c = rhs / kk;
        double a0 = (suy0 - su0 * c) / su20;
        double a1 = (suy1 - su1 * c) / su21;
        fit->piece[0].slope[a] = a0;
        fit->piece[1].slope[a] = a1;
        fit->piece[0].intercept0[a] = c - a0 * cfg->breakpoint;
        fit->piece[1].intercept0[a] = c - a1 * cfg->breakpoint;
        fit->piece[0].intercept_ref[a] = c - a0 * delta;
        fit->piece[1].intercept_ref[a] = c - a1 * delta;
    }
    return 1;
}

/* Each piece is solved in place in fit: no working arrays on the stack. */
int imucal_est_fit(const imucal_est_config_t *cfg, const double state[IMUCAL_STATE_LEN],
                   imucal_model_t model, imucal_fit_t *fit)
{
    double origin = x_origin(cfg);
    unsigned ok[2], k;
    int joint = 0;
    if (model != IMUCAL_MODEL_WEIGHTED && model != IMUCAL_MODEL_OLS && model != IMUCAL_MODEL_HINGE)
        return IMUCAL_EINVAL;
    fit->breakpoint = cfg->breakpoint;
    fit->t_ref = cfg->t_ref;
    fit->model = (uint8_t)model;
    for (k = 0; k < 2u; k++)
        ok[k] = piece_ols(cfg, state + k * IMUCAL_PIECE_LEN, origin, &fit->piece[k]);
    if (model == IMUCAL_MODEL_HINGE && (ok[0] & ok[1] & PIECE_OLS_OK))
        joint = hinge_joint(cfg, state, origin, fit) ? 1 : -1;
    for (k = 0; k < 2u; k++) {
        imucal_piece_fit_t *pf = &fit->piece[k];
        if (model == IMUCAL_MODEL_WEIGHTED) {
            pf->solvable = (uint8_t)((ok[k] & PIECE_BASE_OK) != 0);
            if (pf->solvable)
                piece_weighted(state + k * IMUCAL_PIECE_LEN, origin, pf);
        } else if (joint != 0) {
            pf->solvable = (uint8_t)(joint > 0); /* both usable: the joint solve or none */
        } else {
            pf->solvable = (uint8_t)((ok[k] & PIECE_OLS_OK) != 0); /* OLS, or a hinge piece alone */
        }
        if (!pf->solvable) {
            set_nan3(pf->slope);
            set_nan3(pf->intercept0);
            set_nan3(pf->intercept_ref);
        }
    }
    return IMUCAL_OK;
}

const imucal_piece_fit_t *imucal_fit_piece_for(const imucal_fit_t *fit, double t)
{
    const imucal_piece_fit_t *first, *second;
    if (t >= fit->breakpoint) {
        first = &fit->piece[IMUCAL_HIGH];
        second = &fit->piece[IMUCAL_LOW];
    } else {
        first = &fit->piece[IMUCAL_LOW];
        second = &fit->piece[IMUCAL_HIGH];
    }
    if (first->solvable)
        return first;
    if (second->solvable)
        return second;
    return NULL;
}

int imucal_fit_offset(const imucal_fit_t *fit, double t, double offset[3])
{
    const imucal_piece_fit_t *p = imucal_fit_piece_for(fit, t);
    unsigned a;
    if (p == NULL)
        return 0;
    for (a = 0; a < 3u; a++)
        offset[a] = p->slope[a] * t + p->intercept0[a];
    return 1;
}

int imucal_fit_correction(const imucal_fit_t *fit, double t, double corr[3])
{
    const imucal_piece_fit_t *p = imucal_fit_piece_for(fit, t);
    double x = t - fit->t_ref;
    unsigned a;
    if (p == NULL)
        return 0;
    for (a = 0; a < 3u; a++)
        corr[a] = p->slope[a] * x + p->intercept_ref[a];
    return 1;
}
