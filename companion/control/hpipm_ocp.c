/* A sparse MPC QP (OSQP's form: P upper data, A data, q, l, u) solved by HPIPM's OCP interior point.
 *
 * Compiled at first use against the HPIPM and BLASFEO that CasADi's wheel ships (headers and libraries in the
 * casadi package) by companion/control/hpipm_ocp.py, which also builds the map walked here. The map says, stage
 * by stage, where every entry of HPIPM's dense blocks sits in the QP's data (-1: a structural zero), so the
 * per-tick work in Python is one call; HPIPM's memory is created once and reused by every solve.
 *
 * Per stage k (0..N), in this order: for k < N the gap (the rows that define x_{k+1}): A (nx1*nx, column-major,
 * positions in a), B (nx1*nu), the diagonal of x_{k+1} in those rows (nx1, positions in a), the rows (nx1, row
 * indices: their l = u is the right-hand side); then Q (nx*nx, positions in p), S (nu*nx), R (nu*nu), the
 * variables x_k (nx) and u_k (nu) (indices into q and the solution), C (ng*nx, positions in a), D (ng*nu) and
 * the constraint rows (ng, row indices into l, u and y); then the rows that bound one input (nbu: its index in
 * u_k, the position of its coefficient in a, the row) and those that bound one state (nbx: the same for x_k),
 * which HPIPM takes as boxes (cheaper than general rows).
 */
#include <stdlib.h>
#include <string.h>

#include "hpipm_d_ocp_qp.h"
#include "hpipm_d_ocp_qp_dim.h"
#include "hpipm_d_ocp_qp_ipm.h"
#include "hpipm_d_ocp_qp_sol.h"

#define INF_BOUND 1e8 /* a bound beyond this is absent (CasADi's and acados' convention for HPIPM) */

typedef struct {
    int n;
    int *nx, *nu, *ng, *nbu, *nbx;
    int *map;
    int map_size;
    double *work; /* the dense blocks of one stage, reused stage after stage (HPIPM copies what it is given) */
    double *vec;
    struct d_ocp_qp_dim dim;
    struct d_ocp_qp qp;
    struct d_ocp_qp_sol sol;
    struct d_ocp_qp_ipm_arg arg;
    struct d_ocp_qp_ipm_ws ws;
    void *mem_dim, *mem_qp, *mem_sol, *mem_arg, *mem_ws;
} ocp_t;

static double at(const double *data, int pos) { return pos >= 0 ? data[pos] : 0.0; }

static double clip(double v) { return v < -INF_BOUND ? -INF_BOUND : (v > INF_BOUND ? INF_BOUND : v); }

int hpipm_ocp_map_size(int n, const int *nx, const int *nu, const int *ng, const int *nbu, const int *nbx) {
    int size = 0;
    for (int k = 0; k <= n; ++k) {
        if (k < n) size += nx[k + 1] * (nx[k] + nu[k]) + 2 * nx[k + 1];
        size += nx[k] * nx[k] + nu[k] * nx[k] + nu[k] * nu[k] + nx[k] + nu[k] + ng[k] * (nx[k] + nu[k]) + ng[k];
        size += 3 * (nbu[k] + nbx[k]);
    }
    return size;
}

void *hpipm_ocp_create(int n, const int *nx, const int *nu, const int *ng, const int *nbu, const int *nbx,
                       const int *map, int mode, int iter_max, int comp_res_exit,
                       double mu0, double tol_stat, double tol_eq, double tol_ineq, double tol_comp) {
    ocp_t *o = calloc(1, sizeof(ocp_t));
    if (o == NULL) return NULL;
    o->n = n;
    o->nx = malloc((n + 1) * sizeof(int));
    o->nu = malloc((n + 1) * sizeof(int));
    o->ng = malloc((n + 1) * sizeof(int));
    o->nbu = malloc((n + 1) * sizeof(int));
    o->nbx = malloc((n + 1) * sizeof(int));
    memcpy(o->nbu, nbu, (n + 1) * sizeof(int));
    memcpy(o->nbx, nbx, (n + 1) * sizeof(int));
    memcpy(o->nx, nx, (n + 1) * sizeof(int));
    memcpy(o->nu, nu, (n + 1) * sizeof(int));
    memcpy(o->ng, ng, (n + 1) * sizeof(int));
    o->map_size = hpipm_ocp_map_size(n, nx, nu, ng, nbu, nbx);
    o->map = malloc(o->map_size * sizeof(int));
    memcpy(o->map, map, o->map_size * sizeof(int));
    int big = 1;
    for (int k = 0; k <= n; ++k) {
        int nv = nx[k] + nu[k] + ng[k] + nbu[k] + nbx[k] + (k < n ? nx[k + 1] : 0);
        if (nv * nv > big) big = nv * nv;
    }
    o->work = malloc(big * sizeof(double));
    o->vec = malloc(big * sizeof(double));

    o->mem_dim = malloc(d_ocp_qp_dim_memsize(n));
    d_ocp_qp_dim_create(n, &o->dim, o->mem_dim);
    for (int k = 0; k <= n; ++k) { /* field by field: set_all's argument list differs between HPIPM versions */
        d_ocp_qp_dim_set("nx", k, nx[k], &o->dim);
        d_ocp_qp_dim_set("nu", k, nu[k], &o->dim);
        d_ocp_qp_dim_set("ng", k, ng[k], &o->dim);
        d_ocp_qp_dim_set("nbu", k, nbu[k], &o->dim);
        d_ocp_qp_dim_set("nbx", k, nbx[k], &o->dim);
    }
    o->mem_qp = malloc(d_ocp_qp_memsize(&o->dim));
    d_ocp_qp_create(&o->dim, &o->qp, o->mem_qp);
    o->mem_sol = malloc(d_ocp_qp_sol_memsize(&o->dim));
    d_ocp_qp_sol_create(&o->dim, &o->sol, o->mem_sol);
    o->mem_arg = malloc(d_ocp_qp_ipm_arg_memsize(&o->dim));
    d_ocp_qp_ipm_arg_create(&o->dim, &o->arg, o->mem_arg);
    d_ocp_qp_ipm_arg_set_default((enum hpipm_mode)mode, &o->arg);
    d_ocp_qp_ipm_arg_set("iter_max", &iter_max, &o->arg);
    int one = 1; /* the dynamics' multipliers too (speed_abs leaves them out): callers warm-start from them */
    d_ocp_qp_ipm_arg_set("comp_dual_sol_eq", &one, &o->arg);
    if (comp_res_exit >= 0) d_ocp_qp_ipm_arg_set("comp_res_exit", &comp_res_exit, &o->arg);
    if (mu0 > 0.0) d_ocp_qp_ipm_arg_set("mu0", &mu0, &o->arg);
    if (tol_stat > 0.0) d_ocp_qp_ipm_arg_set("tol_stat", &tol_stat, &o->arg);
    if (tol_eq > 0.0) d_ocp_qp_ipm_arg_set("tol_eq", &tol_eq, &o->arg);
    if (tol_ineq > 0.0) d_ocp_qp_ipm_arg_set("tol_ineq", &tol_ineq, &o->arg);
    if (tol_comp > 0.0) d_ocp_qp_ipm_arg_set("tol_comp", &tol_comp, &o->arg);
    o->mem_ws = malloc(d_ocp_qp_ipm_ws_memsize(&o->dim, &o->arg));
    d_ocp_qp_ipm_ws_create(&o->dim, &o->arg, &o->ws, o->mem_ws);
    return o;
}

/* A new iteration cap (at most the one the workspace was created with: its statistics are sized by it). */
void hpipm_ocp_set_iter_max(void *handle, int iter_max) {
    ocp_t *o = handle;
    d_ocp_qp_ipm_arg_set("iter_max", &iter_max, &o->arg);
}

void hpipm_ocp_free(void *handle) {
    ocp_t *o = handle;
    if (o == NULL) return;
    free(o->nx); free(o->nu); free(o->ng); free(o->nbu); free(o->nbx); free(o->map);
    free(o->work); free(o->vec);
    free(o->mem_dim); free(o->mem_qp); free(o->mem_sol); free(o->mem_arg); free(o->mem_ws);
    free(o);
}

/* One solve: -> HPIPM's status (0 solved, 1 max iter, 2 min step, 3 NaN); x (n vars) and y (m rows, OSQP's sign:
 * P x + q + A'y = 0, y > 0 at an active upper bound) written; iterations into *iters. */
int hpipm_ocp_solve(void *handle, const double *p, const double *a, const double *q, const double *lo,
                    const double *hi, double *x, double *y, int *iters) {
    ocp_t *o = handle;
    const int *m = o->map;
    double *w = o->work, *v = o->vec;
    int n = o->n;
    /* pass 1: the QP into HPIPM, stage by stage */
    for (int k = 0; k <= n; ++k) {
        int nx = o->nx[k], nu = o->nu[k], ng = o->ng[k];
        if (k < n) {
            int nx1 = o->nx[k + 1];
            const int *ma = m, *mb = m + nx1 * nx, *md = mb + nx1 * nu, *mr = md + nx1;
            /* gap row i: d_i x_{k+1,i} + a_i x_k + b_i u_k = rhs_i -> x_{k+1} = A x_k + B u_k + b */
            for (int c = 0; c < nx; ++c)
                for (int r = 0; r < nx1; ++r) w[r + c * nx1] = -at(a, ma[r + c * nx1]) / at(a, md[r]);
            d_ocp_qp_set("A", k, w, &o->qp);
            for (int c = 0; c < nu; ++c)
                for (int r = 0; r < nx1; ++r) w[r + c * nx1] = -at(a, mb[r + c * nx1]) / at(a, md[r]);
            d_ocp_qp_set("B", k, w, &o->qp);
            for (int r = 0; r < nx1; ++r) v[r] = lo[mr[r]] / at(a, md[r]);
            d_ocp_qp_set("b", k, v, &o->qp);
            m = mr + nx1;
        }
        const int *mq = m, *ms = mq + nx * nx, *mR = ms + nu * nx, *mxv = mR + nu * nu, *muv = mxv + nx;
        const int *mc = muv + nu, *mdd = mc + ng * nx, *mrow = mdd + ng * nu;
        for (int i = 0; i < nx * nx; ++i) w[i] = at(p, mq[i]);
        d_ocp_qp_set("Q", k, w, &o->qp);
        if (nu > 0) {
            for (int i = 0; i < nu * nx; ++i) w[i] = at(p, ms[i]);
            d_ocp_qp_set("S", k, w, &o->qp);
            for (int i = 0; i < nu * nu; ++i) w[i] = at(p, mR[i]);
            d_ocp_qp_set("R", k, w, &o->qp);
            for (int i = 0; i < nu; ++i) v[i] = q[muv[i]];
            d_ocp_qp_set("r", k, v, &o->qp);
        }
        for (int i = 0; i < nx; ++i) v[i] = q[mxv[i]];
        d_ocp_qp_set("q", k, v, &o->qp);
        if (ng > 0) {
            for (int i = 0; i < ng * nx; ++i) w[i] = at(a, mc[i]);
            d_ocp_qp_set("C", k, w, &o->qp);
            if (nu > 0) {
                for (int i = 0; i < ng * nu; ++i) w[i] = at(a, mdd[i]);
                d_ocp_qp_set("D", k, w, &o->qp);
            }
            for (int i = 0; i < ng; ++i) v[i] = clip(lo[mrow[i]]);
            d_ocp_qp_set("lg", k, v, &o->qp);
            for (int i = 0; i < ng; ++i) v[i] = clip(hi[mrow[i]]);
            d_ocp_qp_set("ug", k, v, &o->qp);
        }
        m = mrow + ng;
        for (int b = 0; b < 2; ++b) { /* input boxes, then state boxes: a row c z_j within [l, u] */
            int nb = b == 0 ? o->nbu[k] : o->nbx[k];
            if (nb == 0) continue;
            const int *mi = m, *mcoef = m + nb, *mb = m + 2 * nb;
            for (int i = 0; i < nb; ++i) {
                double c = at(a, mcoef[i]), l = lo[mb[i]] / c, u = hi[mb[i]] / c;
                w[i] = clip(c > 0.0 ? l : u);
                v[i] = clip(c > 0.0 ? u : l);
            }
            d_ocp_qp_set(b == 0 ? "idxbu" : "idxbx", k, (void *)mi, &o->qp);
            d_ocp_qp_set(b == 0 ? "lbu" : "lbx", k, w, &o->qp);
            d_ocp_qp_set(b == 0 ? "ubu" : "ubx", k, v, &o->qp);
            m = mb + nb;
        }
    }
    d_ocp_qp_ipm_solve(&o->qp, &o->sol, &o->arg, &o->ws);
    int status = 0;
    d_ocp_qp_ipm_get_status(&o->ws, &status);
    d_ocp_qp_ipm_get_iter(&o->ws, iters);
    /* pass 2: the solution back in the QP's order */
    m = o->map;
    for (int k = 0; k <= n; ++k) {
        int nx = o->nx[k], nu = o->nu[k], ng = o->ng[k];
        if (k < n) {
            int nx1 = o->nx[k + 1];
            const int *md = m + nx1 * (nx + nu), *mr = md + nx1;
            /* HPIPM's pi_k multiplies x_{k+1} - A x_k - B u_k - b; the QP's row is d (that): y = -pi / d */
            d_ocp_qp_sol_get_pi(k, &o->sol, v);
            for (int r = 0; r < nx1; ++r) y[mr[r]] = -v[r] / at(a, md[r]);
            m = mr + nx1;
        }
        const int *mxv = m + nx * nx + nu * nx + nu * nu, *muv = mxv + nx, *mrow = muv + nu + ng * (nx + nu);
        d_ocp_qp_sol_get_x(k, &o->sol, v);
        for (int i = 0; i < nx; ++i) x[mxv[i]] = v[i];
        if (nu > 0) {
            d_ocp_qp_sol_get_u(k, &o->sol, v);
            for (int i = 0; i < nu; ++i) x[muv[i]] = v[i];
        }
        if (ng > 0) {
            d_ocp_qp_sol_get_lam_ug(k, &o->sol, v);
            d_ocp_qp_sol_get_lam_lg(k, &o->sol, w);
            for (int i = 0; i < ng; ++i) y[mrow[i]] = v[i] - w[i];
        }
        m = mrow + ng;
        int nbu = o->nbu[k], nbx = o->nbx[k];
        if (nbu + nbx > 0) { /* HPIPM's box multipliers: inputs first; the row's is (lam_ub - lam_lb) / c */
            d_ocp_qp_sol_get_lam_ub(k, &o->sol, v);
            d_ocp_qp_sol_get_lam_lb(k, &o->sol, w);
            for (int b = 0, off = 0; b < 2; ++b) {
                int nb = b == 0 ? nbu : nbx;
                const int *mcoef = m + nb, *mb = m + 2 * nb;
                for (int i = 0; i < nb; ++i) y[mb[i]] = (v[off + i] - w[off + i]) / at(a, mcoef[i]);
                off += nb;
                m = mb + nb;
            }
        }
    }
    return status;
}
