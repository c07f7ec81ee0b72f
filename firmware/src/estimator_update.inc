/* The update rule of SPEC §8.3/§8.4 for one scalar type, included by
 * estimator.c (double: the product) and by the Cortex-M4 bench (float: for
 * the record only). Define IMUCAL_REAL and IMUCAL_UPDATE_FN first.
 * The operation order is the reference's; do not "simplify" it. */
static int IMUCAL_UPDATE_FN(IMUCAL_REAL *st, IMUCAL_REAL t, const IMUCAL_REAL *y,
                            IMUCAL_REAL origin, IMUCAL_REAL bp, IMUCAL_REAL min_dt,
                            IMUCAL_REAL n_cap, IMUCAL_REAL decay, int gate)
{
    IMUCAL_REAL x, x2, x3, x4, *p;
    unsigned i;
    int result = IMUCAL_EST_ACCEPTED;
    if (gate && min_dt > 0) {
        IMUCAL_REAL last = st[IMUCAL_T_LAST];
        if (last == last) { /* not NaN */
            IMUCAL_REAL d = t - last;
            if (d < 0)
                d = -d;
            if (!(d >= min_dt))
                return 0;
        }
    }
    x = t - origin;
    x2 = x * x;
    x3 = x2 * x;
    x4 = x3 * x;
    p = st + (t >= bp ? IMUCAL_PIECE_LEN : 0u);
    p[IMUCAL_N] += 1;
    p[IMUCAL_SX] += x;
    p[IMUCAL_SX2] += x2;
    p[IMUCAL_SX3] += x3;
    p[IMUCAL_SX4] += x4;
    for (i = 0; i < 3u; i++) {
        p[IMUCAL_SY + i] += y[i];
        p[IMUCAL_SXY + i] += x * y[i];
        p[IMUCAL_SX2Y + i] += x2 * y[i];
        p[IMUCAL_SX3Y + i] += x3 * y[i];
    }
    st[IMUCAL_T_LAST] = t;
    if (p[IMUCAL_N] >= n_cap) {
        for (i = 0; i < IMUCAL_PIECE_LEN; i++)
            p[i] *= decay;
        result |= IMUCAL_EST_DECAYED;
    }
    return result;
}
