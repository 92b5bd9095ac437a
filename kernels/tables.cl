/*
 * tables.cl -- the 1-D Gaussian factors of every emitter, in float64, stored in the
 * accumulation precision.
 *
 * For an emitter window and aperture term l the factor at sample j is
 *     T(j) = c * exp(-q * u(j)^2),   u(j) = u0 + du * j
 * with complex c, q from the host (Collins integral of one Gaussian aperture term:
 * q = k^2 / (4 alpha), c = A_l sqrt(pi / alpha) times the emitter prefactor for X tables).
 * The exponent's imaginary part reaches 1e5 rad at the sensor edge: it is formed and reduced
 * in double, and only the final value is rounded to REAL.
 *
 * Build-time constants (-D):
 *   REAL   float | double   storage type of the tables (the evaluation is always double)
 *
 * Kernel tables, NDRange (max_len, n_rows):
 *   params  double8[n_rows]  (Re c, Im c, Re q, Im q, u0, du, 0, 0), one per (emitter, term)
 *   offset  int[n_rows]      start of the row's samples in tr/ti
 *   length  int[n_rows]      number of samples of the row
 *   tr, ti  REAL[]           output, real and imaginary parts
 */

#pragma OPENCL EXTENSION cl_khr_fp64 : enable

__kernel void tables(__global const double8 *params,
                     __global const int *offset,
                     __global const int *length,
                     __global REAL *tr,
                     __global REAL *ti)
{
    const int j = get_global_id(0);
    const int r = get_global_id(1);
    if (j >= length[r])
        return;
    const double8 p = params[r];
    const double u = p.s4 + p.s5 * (double)j;
    const double u2 = u * u;
    const double er = -p.s2 * u2;
    const double ei = -p.s3 * u2;
    const double mag = exp(er);
    double cs;
    const double sn = sincos(ei, &cs);
    const double vr = mag * cs;
    const double vi = mag * sn;
    tr[offset[r] + j] = (REAL)(p.s0 * vr - p.s1 * vi);
    ti[offset[r] + j] = (REAL)(p.s0 * vi + p.s1 * vr);
}
