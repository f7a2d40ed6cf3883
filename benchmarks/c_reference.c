/* Plain C reference loops for the scalar tank (LAB.md sections 4 and 5).
 *
 * Compiled by benchmarks/cref.py at benchmark time with the system C compiler
 * (gcc -O2 -shared -fPIC) and called through ctypes on numpy buffers.
 *
 * kf_scalar: the lab's time-varying recursion, storing the predicted estimate
 * xhat[k] = x(k|k-1) and its covariance P[k] for k = 0..N (N + 1 values each):
 *
 *     L[k]      = a P[k] c / (r + c P[k] c)
 *     xhat[k+1] = a xhat[k] + b u[k] + L[k] (y[k] - c xhat[k] - d u[k])
 *     P[k+1]    = q + (a - L[k] c) P[k] a
 *
 * ss_scalar: the steady-state filter with a constant gain L, storing xhat[0..N].
 */

#include <stdint.h>

void kf_scalar(int64_t n, double a, double b, double c, double d, double q, double r,
               double x0, double p0, const double *y, const double *u, double *xp,
               double *pp)
{
    double x = x0, p = p0;
    for (int64_t k = 0; k < n; ++k) {
        xp[k] = x;
        pp[k] = p;
        double l = a * p * c / (r + c * p * c);
        x = a * x + b * u[k] + l * (y[k] - c * x - d * u[k]);
        p = q + (a - l * c) * p * a;
    }
    xp[n] = x;
    pp[n] = p;
}

void ss_scalar(int64_t n, double a, double b, double c, double d, double l, double x0,
               const double *y, const double *u, double *xp)
{
    double x = x0;
    for (int64_t k = 0; k < n; ++k) {
        xp[k] = x;
        x = a * x + b * u[k] + l * (y[k] - c * x - d * u[k]);
    }
    xp[n] = x;
}
