/* Plain C references for `piezo-workbench bench` (issue 18): the exact n = 1
 * Bouc-Wen step over the 40 000-sample reference sweep, serial (one candidate) and
 * eight candidates in lock-step. Same arithmetic as src/hysteresis/bouc_wen
 * (exact_step_n1 and relax), written as the textbook step h0 + (a - c h0) R. Build: cc -O3 -march=native -o bw_reference
 * benches/bw_reference.c -lm; run: ./bw_reference (prints JSON, ns per sample). */
#include <math.h>
#include <stdio.h>
#include <time.h>

#define N 40000
#define LANES 8

static inline double relax(double c, double v) {
    double x = c * v;
    if (fabs(x) < 0.02)
        return v * (1.0 - 0.5 * x * (1.0 - (1.0 / 3.0) * x * (1.0 - 0.25 * x * (1.0 - 0.2 * x))));
    return -expm1(-x) / c;
}

static inline double step(double alpha, double beta, double gamma, double h0, double du) {
    if (du == 0.0) return h0;
    double s = du > 0.0 ? 1.0 : -1.0, v = fabs(du);
    double a = s * alpha;
    int pos = h0 > 0.0 || (h0 == 0.0 && a >= 0.0);
    double sg = s * gamma;
    double c = pos ? beta + sg : beta - sg;
    double slope0 = a - c * h0;
    double h1 = h0 + slope0 * relax(c, v);
    if (h0 * h1 >= 0.0 || !isfinite(h1)) return h1;
    double q = -h0 / slope0, cq = c * q, v_star;
    if (fabs(cq) < 1e-12) v_star = q;
    else if (cq < 1.0) v_star = -log1p(-cq) / c;
    else v_star = v;
    double w = v - v_star > 0.0 ? v - v_star : 0.0;
    double c_other = pos ? beta - sg : beta + sg;
    return a * relax(c_other, w);
}

static double now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec + 1e-9 * t.tv_nsec;
}

static double u[N], du[N], x[N], out[N];

int main(void) {
    for (int i = 0; i < N; i++) u[i] = 65.0 * (1.0 - cos(2.0 * M_PI * 0.5 * i / 10000.0));
    du[0] = 0.0;
    for (int i = 1; i < N; i++) du[i] = u[i] - u[i - 1];
    double k = 0.36, alpha = 0.06, beta = 0.008, gamma = 0.004;
    for (int i = 0; i < N; i++) x[i] = k * u[i];
    int reps = 200;
    double best_serial = 1e30, best_lanes = 1e30, sink = 0.0;
    for (int run = 0; run < 7; run++) {
        double t0 = now();
        for (int r = 0; r < reps; r++) {
            double h = 0.0;
            for (int i = 0; i < N; i++) {
                h = step(alpha, beta, gamma, h, du[i]);
                out[i] = k * u[i] + h;
            }
            sink += out[N - 1];
        }
        double ns = (now() - t0) * 1e9 / ((double)reps * N);
        if (ns < best_serial) best_serial = ns;

        double a[LANES], b[LANES], g[LANES], h[LANES], sse[LANES];
        for (int j = 0; j < LANES; j++) {
            a[j] = alpha * (1.0 + 0.01 * j);
            b[j] = beta;
            g[j] = gamma * (1.0 - 0.02 * j);
        }
        int lreps = reps / 4;
        t0 = now();
        for (int r = 0; r < lreps; r++) {
            for (int j = 0; j < LANES; j++) h[j] = 0.0, sse[j] = 0.0;
            for (int i = 0; i < N; i++) {
                for (int j = 0; j < LANES; j++) {
                    h[j] = step(a[j], b[j], g[j], h[j], du[i]);
                    double e = k * u[i] + h[j] - x[i];
                    sse[j] += e * e;
                }
            }
            for (int j = 0; j < LANES; j++) sink += sse[j];
        }
        ns = (now() - t0) * 1e9 / ((double)lreps * N * LANES);
        if (ns < best_lanes) best_lanes = ns;
    }
    printf("{\"c_serial_ns_per_sample\": %.4f, \"c_lanes_ns_per_sample_candidate\": %.4f, \"sink\": %g}\n",
           best_serial, best_lanes, sink);
    return 0;
}
