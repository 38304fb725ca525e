/*
 * One real-time iteration of the EE-centric MPC, in C: linearise every stage with the
 * casadi-generated functions (fh_stage, mapped over the horizon, and fh_term), build the
 * OCP-QP in HPIPM's structure (x0 eliminated, soft state constraints), solve it with HPIPM's
 * interior-point method, and update the linearisation point. Python calls fh_rti_step once
 * per tick through ctypes; nothing is allocated after fh_rti_create.
 */
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "hpipm_d_ocp_qp.h"
#include "hpipm_d_ocp_qp_dim.h"
#include "hpipm_d_ocp_qp_ipm.h"
#include "hpipm_d_ocp_qp_sol.h"

#define casadi_int long long int
int fh_stage(const double **arg, double **res, casadi_int *iw, double *w, int mem);
int fh_stage_work(casadi_int *sz_arg, casadi_int *sz_res, casadi_int *sz_iw, casadi_int *sz_w);
int fh_term(const double **arg, double **res, casadi_int *iw, double *w, int mem);
int fh_term_work(casadi_int *sz_arg, casadi_int *sz_res, casadi_int *sz_iw, casadi_int *sz_w);

typedef struct {
    int N, nx, nu, ng, ngu, ngN, np, nbx, floor_idx;
    int *idxbx;
    double *box_lo, *box_hi, gear;
    double *lbx, *ubx, *D0;
    int *nxs, *nus, *nbxs, *nbu, *ngs, *nss;
    int *idxbu, **idxs_rev;
    double *theta_lo, *theta_hi; /* bounds of u[idxbu] */
    double *theta_step; int idx_theta; /* |theta_cmd - theta| <= theta_step: servo speed */
    double *lb, *ub, *lbN, *ubN;  /* constraint bounds, per stage row */
    double Zq, zl;                /* slack penalties */
    /* casadi outputs */
    double *f, *A, *B, *Q, *S, *R, *q, *r, *C, *D, *h, *pe;
    double *QN, *qN, *CN, *hN, *peN;
    /* QP data */
    double *b0, *r0, *b, *lg, *ug, *lbu, *ubu, *Zl, *zlv, *ls0;
    double *dx, *du;
    /* casadi work */
    const double **arg; double **res; casadi_int *iw; double *w;
    const double **argN; double **resN; casadi_int *iwN; double *wN;
    /* hpipm */
    struct d_ocp_qp_dim dim; struct d_ocp_qp qp; struct d_ocp_qp_sol sol;
    struct d_ocp_qp_ipm_arg iarg; struct d_ocp_qp_ipm_ws ws;
    void *mdim, *mqp, *msol, *marg, *mws;
} fh_rti;

static double now_ms(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec * 1e3 + t.tv_nsec * 1e-6;
}

static double *zeros(size_t n) { return (double *)calloc(n ? n : 1, sizeof(double)); }

/*
 * Stage k = 1..N-1: input boxes idxbu (hard), state boxes idxbx (soft), general rows: the
 * first ngu depend on the input only (hard), the other ng - ngu on the state (soft). Stage 0
 * (x0 eliminated) keeps the input rows only; stage N keeps the soft state boxes and rows.
 * box_lo[floor_row] is replaced each tick by p[floor_idx] + gear (the floor parameter).
 * Bounds given as +-1e9 are masked out (one-sided constraints).
 */
fh_rti *fh_rti_create(int N, int nx, int nu, int ng, int ngu, int np, int nbu,
                      const int *idxbu, const double *theta_lo, const double *theta_hi,
                      int nbx, const int *idxbx, const double *box_lo, const double *box_hi,
                      int floor_idx, double gear, const double *lb, const double *ub,
                      double Zq, double zl, int iter_max, double tol) {
    fh_rti *s = (fh_rti *)calloc(1, sizeof(fh_rti));
    int ngN = ng - ngu;
    s->N = N; s->nx = nx; s->nu = nu; s->ng = ng; s->ngu = ngu; s->ngN = ngN; s->np = np;
    s->Zq = Zq; s->zl = zl; s->nbx = nbx; s->floor_idx = floor_idx; s->gear = gear;
    s->idxbx = malloc(nbx * sizeof(int)); memcpy(s->idxbx, idxbx, nbx * sizeof(int));
    s->box_lo = zeros(nbx); memcpy(s->box_lo, box_lo, nbx * sizeof(double));
    s->box_hi = zeros(nbx); memcpy(s->box_hi, box_hi, nbx * sizeof(double));
    s->lbx = zeros(nbx * (N + 1)); s->ubx = zeros(nbx * (N + 1));
    s->D0 = zeros(ngu * nu);
    int ns = nbx + ngN; /* every state-dependent bound is soft */
    s->nxs = calloc(N + 1, sizeof(int)); s->nus = calloc(N + 1, sizeof(int));
    s->nbxs = calloc(N + 1, sizeof(int)); s->nbu = calloc(N + 1, sizeof(int));
    s->ngs = calloc(N + 1, sizeof(int)); s->nss = calloc(N + 1, sizeof(int));
    for (int k = 0; k <= N; k++) {
        s->nxs[k] = k == 0 ? 0 : nx; /* x0 is eliminated */
        s->nus[k] = k == N ? 0 : nu;
        s->nbu[k] = k == N ? 0 : nbu;
        s->nbxs[k] = k == 0 ? 0 : nbx;
        s->ngs[k] = k == 0 ? ngu : (k == N ? ngN : ng);
        s->nss[k] = k == 0 ? 0 : ns;
    }
    s->idxbu = malloc(nbu * sizeof(int)); memcpy(s->idxbu, idxbu, nbu * sizeof(int));
    s->theta_lo = zeros(nbu); memcpy(s->theta_lo, theta_lo, nbu * sizeof(double));
    s->theta_hi = zeros(nbu); memcpy(s->theta_hi, theta_hi, nbu * sizeof(double));
    s->theta_step = zeros(nbu); s->idx_theta = -1; /* off until fh_rti_set_theta_step */
    s->lb = zeros(ng); memcpy(s->lb, lb, ng * sizeof(double));
    s->ub = zeros(ng); memcpy(s->ub, ub, ng * sizeof(double));
    s->lbN = zeros(ngN); memcpy(s->lbN, lb + ngu, ngN * sizeof(double));
    s->ubN = zeros(ngN); memcpy(s->ubN, ub + ngu, ngN * sizeof(double));
    s->idxs_rev = calloc(N + 1, sizeof(int *));
    for (int k = 0; k <= N; k++) {
        int nrows = s->nbu[k] + s->nbxs[k] + s->ngs[k];
        s->idxs_rev[k] = malloc((nrows ? nrows : 1) * sizeof(int));
        for (int i = 0; i < nrows; i++) s->idxs_rev[k][i] = -1;
        if (k == 0) continue;
        for (int j = 0; j < nbx; j++) s->idxs_rev[k][s->nbu[k] + j] = j;
        int first_soft_g = s->nbu[k] + nbx + (k == N ? 0 : ngu);
        for (int j = 0; j < ngN; j++) s->idxs_rev[k][first_soft_g + j] = nbx + j;
    }
    s->f = zeros(nx * N); s->A = zeros(nx * nx * N); s->B = zeros(nx * nu * N);
    s->Q = zeros(nx * nx * N); s->S = zeros(nu * nx * N); s->R = zeros(nu * nu * N);
    s->q = zeros(nx * N); s->r = zeros(nu * N); s->C = zeros(ng * nx * N);
    s->D = zeros(ng * nu * N); s->h = zeros(ng * N); s->pe = zeros(3 * N);
    s->QN = zeros(nx * nx); s->qN = zeros(nx); s->CN = zeros(ngN * nx); s->hN = zeros(ngN);
    s->peN = zeros(3);
    s->b0 = zeros(nx); s->r0 = zeros(nu); s->b = zeros(nx * N);
    s->lg = zeros(ng * (N + 1)); s->ug = zeros(ng * (N + 1));
    s->lbu = zeros(nbu * N); s->ubu = zeros(nbu * N);
    int nsmax = ns > ngN ? ns : ngN;
    s->Zl = zeros(nsmax); s->zlv = zeros(nsmax); s->ls0 = zeros(nsmax);
    for (int j = 0; j < nsmax; j++) { s->Zl[j] = Zq; s->zlv[j] = zl; }
    s->dx = zeros(nx); s->du = zeros(nu);

    casadi_int na, nr, ni, nw;
    fh_stage_work(&na, &nr, &ni, &nw);
    s->arg = calloc(na, sizeof(double *)); s->res = calloc(nr, sizeof(double *));
    s->iw = calloc(ni ? ni : 1, sizeof(casadi_int)); s->w = zeros(nw);
    fh_term_work(&na, &nr, &ni, &nw);
    s->argN = calloc(na, sizeof(double *)); s->resN = calloc(nr, sizeof(double *));
    s->iwN = calloc(ni ? ni : 1, sizeof(casadi_int)); s->wN = zeros(nw);

    s->mdim = malloc(d_ocp_qp_dim_memsize(N));
    d_ocp_qp_dim_create(N, &s->dim, s->mdim);
    d_ocp_qp_dim_set_all(s->nxs, s->nus, s->nbxs, s->nbu, s->ngs, s->nss, &s->dim);
    s->mqp = malloc(d_ocp_qp_memsize(&s->dim)); d_ocp_qp_create(&s->dim, &s->qp, s->mqp);
    s->msol = malloc(d_ocp_qp_sol_memsize(&s->dim));
    d_ocp_qp_sol_create(&s->dim, &s->sol, s->msol);
    s->marg = malloc(d_ocp_qp_ipm_arg_memsize(&s->dim));
    d_ocp_qp_ipm_arg_create(&s->dim, &s->iarg, s->marg);
    d_ocp_qp_ipm_arg_set_default(SPEED_ABS, &s->iarg);
    d_ocp_qp_ipm_arg_set_iter_max(&iter_max, &s->iarg);
    d_ocp_qp_ipm_arg_set_tol_stat(&tol, &s->iarg);
    s->mws = malloc(d_ocp_qp_ipm_ws_memsize(&s->dim, &s->iarg));
    d_ocp_qp_ipm_ws_create(&s->dim, &s->iarg, &s->ws, s->mws);
    /* Structure that never changes, and masks for one-sided bounds. */
    double *mask = zeros(nbx + ng);
    for (int k = 0; k <= N; k++) {
        if (s->nbu[k]) d_ocp_qp_set_idxbu(k, s->idxbu, &s->qp);
        if (s->nbxs[k]) {
            d_ocp_qp_set_idxbx(k, s->idxbx, &s->qp);
            for (int j = 0; j < nbx; j++) mask[j] = box_lo[j] > -1e8;
            d_ocp_qp_set_lbx_mask(k, mask, &s->qp);
            for (int j = 0; j < nbx; j++) mask[j] = box_hi[j] < 1e8;
            d_ocp_qp_set_ubx_mask(k, mask, &s->qp);
        }
        int off = k == N ? ngu : 0, rows = s->ngs[k];
        for (int j = 0; j < rows; j++) mask[j] = lb[off + j] > -1e8;
        d_ocp_qp_set_lg_mask(k, mask, &s->qp);
        for (int j = 0; j < rows; j++) mask[j] = ub[off + j] < 1e8;
        d_ocp_qp_set_ug_mask(k, mask, &s->qp);
        if (s->nss[k]) {
            d_ocp_qp_set_idxs_rev(k, s->idxs_rev[k], &s->qp);
            d_ocp_qp_set_Zl(k, s->Zl, &s->qp); d_ocp_qp_set_Zu(k, s->Zl, &s->qp);
            d_ocp_qp_set_zl(k, s->zlv, &s->qp); d_ocp_qp_set_zu(k, s->zlv, &s->qp);
            d_ocp_qp_set_lls(k, s->ls0, &s->qp); d_ocp_qp_set_lus(k, s->ls0, &s->qp);
        }
    }
    free(mask);
    return s;
}

/*
 * x0 (nx): measured state; xbar ((N+1) nx), ubar (N nu): linearisation point, updated in
 * place to the new solution; p ((N+1) np): per-stage parameters. pe_out ((N+1) 3): EE
 * positions along the linearisation point. info (5): status, iterations, lin ms, qp ms
 * (building + solving), of which building ms.
 */
int fh_rti_step(fh_rti *s, const double *x0, double *xbar, double *ubar, const double *p,
                double *pe_out, double *info) {
    int N = s->N, nx = s->nx, nu = s->nu, ng = s->ng, ngu = s->ngu, ngN = s->ngN;
    double t0 = now_ms();
    s->arg[0] = xbar; s->arg[1] = ubar; s->arg[2] = p;
    double *outs[12] = {s->f, s->A, s->B, s->Q, s->S, s->R, s->q, s->r, s->C, s->D, s->h, s->pe};
    for (int i = 0; i < 12; i++) s->res[i] = outs[i];
    if (fh_stage(s->arg, s->res, s->iw, s->w, 0)) return -10;
    s->argN[0] = xbar + N * nx; s->argN[1] = p + N * s->np;
    double *outsN[5] = {s->QN, s->qN, s->CN, s->hN, s->peN};
    for (int i = 0; i < 5; i++) s->resN[i] = outsN[i];
    if (fh_term(s->argN, s->resN, s->iwN, s->wN, 0)) return -11;
    double t1 = now_ms();

    /* Stage 0: x0 eliminated; dx0 = x0 - xbar0 moves into b0, r0 and the bounds. */
    double *dx0 = s->dx;
    for (int i = 0; i < nx; i++) dx0[i] = x0[i] - xbar[i];
    for (int k = 0; k < N; k++) {
        const double *A = s->A + k * nx * nx;
        double *bk = s->b + k * nx;
        for (int i = 0; i < nx; i++) bk[i] = s->f[k * nx + i] - xbar[(k + 1) * nx + i];
        if (k == 0)
            for (int j = 0; j < nx; j++)
                for (int i = 0; i < nx; i++) bk[i] += A[j * nx + i] * dx0[j];
        double *lg = s->lg + k * ng, *ug = s->ug + k * ng;
        const double *hk = s->h + k * ng;
        int rows = k == 0 ? ngu : ng;
        for (int i = 0; i < rows; i++) {
            lg[i] = s->lb[i] > -1e8 ? s->lb[i] - hk[i] : 0.0;
            ug[i] = s->ub[i] < 1e8 ? s->ub[i] - hk[i] : 0.0;
        }
        if (k > 0) {
            double *lbx = s->lbx + k * s->nbx, *ubx = s->ubx + k * s->nbx;
            for (int j = 0; j < s->nbx; j++) {
                double lo = s->box_lo[j], hi = s->box_hi[j], xv = xbar[k * nx + s->idxbx[j]];
                if (j == s->nbx - 1) lo = p[k * s->np + s->floor_idx] + s->gear;
                lbx[j] = lo > -1e8 ? lo - xv : 0.0; ubx[j] = hi < 1e8 ? hi - xv : 0.0;
            }
        }
        double *lbu = s->lbu + k * 4, *ubu = s->ubu + k * 4;
        for (int i = 0; i < 4; i++) {
            double u = ubar[k * nu + s->idxbu[i]], lo = s->theta_lo[i], hi = s->theta_hi[i];
            if (s->idx_theta >= 0) {
                /* The servo's speed (theta_cmd - theta) / beta is capped: about the measured
                 * angle at stage 0, about the linearisation point further on (a box on the
                 * input, so the QP keeps its size). Clamped so the box never empties. */
                double th = k == 0 ? x0[s->idx_theta + i] : xbar[k * nx + s->idx_theta + i];
                double a = th - s->theta_step[i], b = th + s->theta_step[i];
                lo = a > lo ? (a < hi ? a : hi) : lo;
                hi = b < hi ? (b > lo ? b : lo) : hi;
            }
            lbu[i] = lo - u; ubu[i] = hi - u;
        }
    }
    /* r0 += S0 dx0 (S is nu x nx, column major); stage-0 input rows see C0 dx0. */
    for (int i = 0; i < nu; i++) s->r0[i] = s->r[i];
    for (int j = 0; j < nx; j++)
        for (int i = 0; i < nu; i++) s->r0[i] += s->S[j * nu + i] * dx0[j];
    for (int i = 0; i < ngu; i++) {
        double c = 0;
        for (int j = 0; j < nx; j++) c += s->C[j * ng + i] * dx0[j];
        s->lg[i] -= c; s->ug[i] -= c;
    }
    double *lgN = s->lg + N * ng, *ugN = s->ug + N * ng;
    for (int i = 0; i < ngN; i++) {
        lgN[i] = s->lbN[i] > -1e8 ? s->lbN[i] - s->hN[i] : 0.0;
        ugN[i] = s->ubN[i] < 1e8 ? s->ubN[i] - s->hN[i] : 0.0;
    }
    {
        double *lbx = s->lbx + N * s->nbx, *ubx = s->ubx + N * s->nbx;
        for (int j = 0; j < s->nbx; j++) {
            double lo = s->box_lo[j], hi = s->box_hi[j], xv = xbar[N * nx + s->idxbx[j]];
            if (j == s->nbx - 1) lo = p[N * s->np + s->floor_idx] + s->gear;
            lbx[j] = lo > -1e8 ? lo - xv : 0.0; ubx[j] = hi < 1e8 ? hi - xv : 0.0;
        }
    }

    /* Stage 0 takes only the input rows of D: pack its first ngu rows. */
    double *D0 = s->D0;
    for (int j = 0; j < nu; j++)
        for (int i = 0; i < ngu; i++) D0[j * ngu + i] = s->D[j * ng + i];
    d_ocp_qp_set_B(0, s->B, &s->qp);
    d_ocp_qp_set_b(0, s->b, &s->qp);
    d_ocp_qp_set_R(0, s->R, &s->qp);
    d_ocp_qp_set_r(0, s->r0, &s->qp);
    d_ocp_qp_set_D(0, D0, &s->qp);
    d_ocp_qp_set_lg(0, s->lg, &s->qp); d_ocp_qp_set_ug(0, s->ug, &s->qp);
    d_ocp_qp_set_lbu(0, s->lbu, &s->qp); d_ocp_qp_set_ubu(0, s->ubu, &s->qp);
    for (int k = 1; k < N; k++) {
        d_ocp_qp_set_A(k, s->A + k * nx * nx, &s->qp);
        d_ocp_qp_set_B(k, s->B + k * nx * nu, &s->qp);
        d_ocp_qp_set_b(k, s->b + k * nx, &s->qp);
        d_ocp_qp_set_Q(k, s->Q + k * nx * nx, &s->qp);
        d_ocp_qp_set_S(k, s->S + k * nu * nx, &s->qp);
        d_ocp_qp_set_R(k, s->R + k * nu * nu, &s->qp);
        d_ocp_qp_set_q(k, s->q + k * nx, &s->qp);
        d_ocp_qp_set_r(k, s->r + k * nu, &s->qp);
        d_ocp_qp_set_C(k, s->C + k * ng * nx, &s->qp);
        d_ocp_qp_set_D(k, s->D + k * ng * nu, &s->qp);
        d_ocp_qp_set_lg(k, s->lg + k * ng, &s->qp); d_ocp_qp_set_ug(k, s->ug + k * ng, &s->qp);
        d_ocp_qp_set_lbu(k, s->lbu + k * 4, &s->qp); d_ocp_qp_set_ubu(k, s->ubu + k * 4, &s->qp);
        d_ocp_qp_set_lbx(k, s->lbx + k * s->nbx, &s->qp);
        d_ocp_qp_set_ubx(k, s->ubx + k * s->nbx, &s->qp);
    }
    d_ocp_qp_set_lbx(N, s->lbx + N * s->nbx, &s->qp);
    d_ocp_qp_set_ubx(N, s->ubx + N * s->nbx, &s->qp);
    d_ocp_qp_set_Q(N, s->QN, &s->qp);
    d_ocp_qp_set_q(N, s->qN, &s->qp);
    d_ocp_qp_set_C(N, s->CN, &s->qp);
    d_ocp_qp_set_lg(N, lgN, &s->qp); d_ocp_qp_set_ug(N, ugN, &s->qp);

    double t1b = now_ms();
    d_ocp_qp_ipm_solve(&s->qp, &s->sol, &s->iarg, &s->ws);
    int status, iter;
    d_ocp_qp_ipm_get_status(&s->ws, &status);
    d_ocp_qp_ipm_get_iter(&s->ws, &iter);
    double t2 = now_ms();
    for (int k = 0; k < N; k++)
        for (int i = 0; i < 3; i++) pe_out[k * 3 + i] = s->pe[k * 3 + i];
    for (int i = 0; i < 3; i++) pe_out[N * 3 + i] = s->peN[i];
    info[0] = status; info[1] = iter; info[2] = t1 - t0; info[3] = t2 - t1; info[4] = t1b - t1;
    if (status != 0 && status != 1) return status; /* 1 = max iterations: still usable */
    /* Full Newton step on the linearisation point. */
    for (int i = 0; i < nx; i++) xbar[i] = x0[i];
    for (int k = 0; k < N; k++) {
        d_ocp_qp_sol_get_u(k, &s->sol, s->du);
        for (int i = 0; i < nu; i++) ubar[k * nu + i] += s->du[i];
        d_ocp_qp_sol_get_x(k + 1, &s->sol, s->dx);
        for (int i = 0; i < nx; i++) xbar[(k + 1) * nx + i] += s->dx[i];
    }
    return status;
}

/* Servo speed limit as a bound on theta_cmd - theta (rad per joint); theta at x[idx_theta]. */
void fh_rti_set_theta_step(fh_rti *s, const double *step, int idx_theta) {
    memcpy(s->theta_step, step, 4 * sizeof(double));
    s->idx_theta = idx_theta;
}

/* Tune the interior-point method (HPIPM field names: mu0, tol_stat, iter_max, ...). */
void fh_rti_set_double(fh_rti *s, char *field, double value) {
    d_ocp_qp_ipm_arg_set(field, &value, &s->iarg);
}

void fh_rti_set_int(fh_rti *s, char *field, int value) {
    d_ocp_qp_ipm_arg_set(field, &value, &s->iarg);
}
