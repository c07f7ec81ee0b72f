/* The board's temperature-offset estimator, SPEC §7.2 and §8.
 *
 * One sensor (3 axes) is 35 doubles (280 B; 560 B for gyro + accel): the
 * running sums of US 2014/0074420 A1 for a low and a high piece plus t_last.
 * Every update forms its terms in the operation order of the Python
 * reference (firmware_protocol/estimator.py), in binary64, so a board and
 * the station hold bit-identical states for the same points:
 *
 *     x = T - origin;  x2 = x*x;  x3 = x2*x;  x4 = x3*x
 *     terms += (1, x, x2, x3, x4, y, x*y, x2*y, x3*y)     (per axis)
 *     t_last = T;  if (N >= n_cap) the piece's 17 terms *= decay
 *
 * Fits are solved in binary64 from the stored terms, also in the
 * reference's order, so slopes, intercepts, spreads and solvability agree
 * bit for bit; the fourth root of the spread uses a correctly rounded
 * square root of our own (fmath.h), so no libm is needed.
 */
#ifndef IMUCAL_ESTIMATOR_H
#define IMUCAL_ESTIMATOR_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define IMUCAL_STATE_LEN 35u
#define IMUCAL_PIECE_LEN 17u
#define IMUCAL_T_LAST 34u
#define IMUCAL_LOW 0u
#define IMUCAL_HIGH 1u

/* Term offsets inside one piece. */
#define IMUCAL_N 0u
#define IMUCAL_SX 1u
#define IMUCAL_SX2 2u
#define IMUCAL_SX3 3u
#define IMUCAL_SX4 4u
#define IMUCAL_SY 5u
#define IMUCAL_SXY 8u
#define IMUCAL_SX2Y 11u
#define IMUCAL_SX3Y 14u

/* The NVM model byte (§7.1). */
typedef enum {
    IMUCAL_MODEL_WEIGHTED = 0, /* seed eq. 7/13 */
    IMUCAL_MODEL_OLS = 1,
    IMUCAL_MODEL_HINGE = 2
} imucal_model_t;

/* The estimator's parameters, as doubles (a record's f32 fields widened). */
typedef struct {
    double breakpoint;
    double t_ref;
    double min_dt;
    double n_cap;
    double decay;
    double min_spread;
    uint8_t centred; /* x = T - t_ref when 1, x = T when 0 */
} imucal_est_config_t;

/* What imucal_est_add did. */
#define IMUCAL_EST_ACCEPTED 1
#define IMUCAL_EST_DECAYED 2

/* The defaults of §7.1 (breakpoint = t_ref = 25, min_dt 1, n_cap 3000,
 * decay 0.9 as the double 0.9, min_spread 2, centred). */
void imucal_est_config_default(imucal_est_config_t *cfg);

/* IMUCAL_OK when the reference would accept these parameters (all finite,
 * min_dt and min_spread >= 0, 0 < decay <= 1, n_cap > 0); a board runs a
 * sensor whose record fails this uncompensated (§5.8). */
int imucal_est_config_check(const imucal_est_config_t *cfg);

/* An empty state: zeros, t_last NaN. */
void imucal_est_clear(double state[IMUCAL_STATE_LEN]);

/* IMUCAL_OK when a stored state is usable: sums finite, both N >= 0,
 * t_last finite or NaN (the reference's set_state rule). */
int imucal_est_state_check(const double state[IMUCAL_STATE_LEN]);

/* Offer one point (T in degC, offsets per axis). Returns a combination of
 * IMUCAL_EST_ACCEPTED / IMUCAL_EST_DECAYED (0 = refused by the dT gate), or
 * IMUCAL_EINVAL for a non-finite input, which is never applied.
 * gate = 0 skips the dT test (replaying points already gated). */
int imucal_est_add(const imucal_est_config_t *cfg, double state[IMUCAL_STATE_LEN], double t,
                   const double y[3], int gate);

typedef struct {
    double n;
    double spread;       /* quartic mean of |xj - xi| over distinct pairs, degC (v1.1);
                            0 when N < 2 or D <= 0 */
    uint8_t solvable;
    double slope[3];     /* per degC; NaN when not solvable */
    double intercept0[3]; /* offset at T = 0 degC (not at t_ref); NaN when not solvable */
    double intercept_ref[3]; /* at x = 0 (T = t_ref when centred), as §8.5 computes it;
                                the §8.6 correction uses this one. NaN when not solvable */
} imucal_piece_fit_t;

typedef struct {
    imucal_piece_fit_t piece[2]; /* IMUCAL_LOW, IMUCAL_HIGH */
    double breakpoint;
    double t_ref;
    uint8_t model;
} imucal_fit_t;

/* Solve both pieces; IMUCAL_EINVAL for an unknown model. Each piece is
 * solved straight into fit (no working arrays on the stack: 152 B frame on
 * the M4), so fit must not overlap state. */
int imucal_est_fit(const imucal_est_config_t *cfg, const double state[IMUCAL_STATE_LEN],
                   imucal_model_t model, imucal_fit_t *fit);

/* The piece that compensates t after the §8.6 fallback (high owns t ==
 * breakpoint), or NULL when neither is solvable. */
const imucal_piece_fit_t *imucal_fit_piece_for(const imucal_fit_t *fit, double t);

/* offset[i] = slope[i] * t + intercept0[i] of that piece; returns 1, or 0
 * (offset untouched) when no piece is solvable. No clamping here: the
 * calibrated range belongs to the record (imucal_board). */
int imucal_fit_offset(const imucal_fit_t *fit, double t, double offset[3]);

/* The §8.6 (v1.1) correction c = slope * (t - t_ref) + intercept_ref of the
 * piece for t, the form the board subtracts (going through intercept0 would
 * round once more); 1, or 0 (corr untouched) when no piece is solvable. */
int imucal_fit_correction(const imucal_fit_t *fit, double t, double corr[3]);

#ifdef __cplusplus
}
#endif

#endif
