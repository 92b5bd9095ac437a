/*
 * tables.cl -- the 1-D Gaussian factors of every emitter, arguments in float64.
 *
 * For an emitter window and aperture term l the factor at sample j is
 *     T(j) = c * exp(-q * u(j)^2),   u(j) = u0 + du * j
 * with complex c, q from the host (Collins integral of one Gaussian aperture term:
 * q = k^2 / (4 alpha), c = A_l sqrt(pi / alpha) times the emitter prefactor for X tables).
 * The exponent's imaginary part reaches 1e5 rad: it is formed in double and reduced modulo
 * 2 pi there; only then is exp evaluated, in REAL (a float32 exp of a reduced argument is as
 * accurate as rounding the float64 value to float32). Each work-item evaluates 16 consecutive
 * samples as explicit vectors, which CPU drivers map onto SIMD maths.
 *
 * Build-time constants (-D):
 *   REAL   float | double   type of the exp/sincos evaluation and of the stored tables
 *
 * Kernel tables, NDRange (n_chunks), 16 samples per chunk (row lengths are multiples of 16):
 *   params     double8[n_rows]  (Re c, Im c, Re q, Im q, u0, du, 0, 0), one per (emitter, term)
 *   chunk_row  int[n_chunks]    row of each chunk
 *   chunk_pos  int[n_chunks]    first sample of the chunk within its row
 *   offset     int[n_rows]      start of the row's samples in tr/ti
 *   tr, ti     REAL[]           output, real and imaginary parts
 */

#pragma OPENCL EXTENSION cl_khr_fp64 : enable

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
typedef CAT(REAL, 16) realv;
#define TO_REALV CAT(convert_, CAT(REAL, 16))

#define TWO_PI 6.283185307179586
/* adding and subtracting 1.5 * 2^52 rounds a double to an integer with vector adds only */
#define ROUND_MAGIC 6755399441055744.0

__kernel void tables(__global const double8 *params,
                     __global const int *chunk_row,
                     __global const int *chunk_pos,
                     __global const int *offset,
                     __global REAL *tr,
                     __global REAL *ti)
{
    const int c = get_global_id(0);
    const int r = chunk_row[c];
    const int j0 = chunk_pos[c];
    const double8 p = params[r];
    const double16 lanes = (double16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    const double16 u = (double16)(p.s4 + p.s5 * (double)j0) + (double16)(p.s5) * lanes;
    const double16 u2 = u * u;
    const double16 er = (double16)(-p.s2) * u2;
    double16 ei = (double16)(-p.s3) * u2;
    ei -= ((ei * (1.0 / TWO_PI) + ROUND_MAGIC) - ROUND_MAGIC) * TWO_PI;
    const realv mag = exp(TO_REALV(er));
    realv cs;
    const realv sn = sincos(TO_REALV(ei), &cs);
    const realv vr = mag * cs;
    const realv vi = mag * sn;
    const realv cr = (realv)((REAL)p.s0);
    const realv ci = (realv)((REAL)p.s1);
    vstore16(cr * vr - ci * vi, 0, tr + offset[r] + j0);
    vstore16(cr * vi + ci * vr, 0, ti + offset[r] + j0);
}
