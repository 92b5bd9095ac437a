/*
 * render.cl -- accumulate the fields of many point emitters, per pixel, for a whole frame.
 *
 * Each emitter's field on the sensor is a rank-L sum of separable Gaussian terms
 *     f_e(col, row) = sum_l X_{e,l}(col) * Y_{e,l}(row)
 * (Wen-Breazeale aperture expansion, Collins integral); the 1-D factors X, Y are tabulated in
 * float64 (tables kernel or host) on tile-aligned windows and stored planar (real, imaginary).
 * The frame is cut into tiles of TILE_ROWS x TILE_COLS pixels; the host bins emitters into the
 * tiles their elliptical footprint touches (CSR lists), so a pixel only loops over the emitters
 * that can reach it and the cost scales with covered pixels, not frame size x emitters.
 *
 * Build-time constants (-D):
 *   REAL       float | double   precision of the accumulation (double needs cl_khr_fp64)
 *   NTERMS     number of Gaussian terms L (10 or 15)
 *   VW         columns per work-item: 1, 2, 4, 8 or 16 (explicit SIMD on CPUs, 1 on GPUs)
 *   RB         rows per work-item (register blocking; divides TILE_ROWS)
 *   TILE_ROWS  tile height in pixels
 *   TILE_COLS  tile width in pixels (a multiple of VW)
 *   INV_TAPER  1 / width (in rho^2) of the linear fall of the footprint weight to 0 at its edge
 *   MODE       0 intensity |sum f|^2, 1 modulus |sum f|, 2 field sum f (REAL2 out),
 *              3 incoherent intensity sum |f|^2, 4 incoherent modulus sum |f|
 *
 * Kernel accumulate, NDRange (padded_cols / VW, padded_rows / RB),
 * work-group (k * TILE_COLS / VW, TILE_ROWS / RB) for k whole tiles per row:
 *   n_tiles_x   int          tiles per row of tiles
 *   tile_start  int[T + 1]   CSR offsets into tile_list
 *   tile_list   int[]        emitter indices, per tile
 *   em_win      int4[E]      (col0, row0, ncols, nrows) of the emitter's table window
 *   em_off      int2[E]      offsets of the emitter's X and Y tables (X: NTERMS * ncols, Y: NTERMS * nrows)
 *   em_mask     REAL4[E]     footprint ellipse: (centre col, centre row, 1 / radius_col^2, 1 / radius_row^2)
 *   xr, xi      REAL[]       X tables, real and imaginary parts, layout [l][col - col0]
 *   yr, yi      REAL[]       Y tables, layout [l][row - row0]
 *   out         REAL[] or REAL2[] (MODE 2)   padded_rows x padded_cols, row-major
 *   out_cols    int          padded_cols
 */

#if REAL == double
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#endif

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)

#if VW == 1
typedef REAL realv;
#define VLOAD(p) (*(p))
#define VSTORE(v, p) (*(p) = (v))
#define LANE_OFFSETS ((REAL)0)
#else
typedef CAT(REAL, VW) realv;
/* X tables are laid out on tile-aligned windows, so every vector load is aligned */
#define VLOAD(p) (*(__global const realv *)(p))
#define VSTORE(v, p) CAT(vstore, VW)(v, 0, p)
#if VW == 2
#define LANE_OFFSETS ((realv)(0, 1))
#elif VW == 4
#define LANE_OFFSETS ((realv)(0, 1, 2, 3))
#elif VW == 8
#define LANE_OFFSETS ((realv)(0, 1, 2, 3, 4, 5, 6, 7))
#else
#define LANE_OFFSETS ((realv)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15))
#endif
#endif

typedef CAT(REAL, 2) real2;
typedef CAT(REAL, 4) real4;

__kernel void accumulate(const int n_tiles_x,
                         __global const int *tile_start,
                         __global const int *tile_list,
                         __global const int4 *em_win,
                         __global const int2 *em_off,
                         __global const real4 *em_mask,
                         __global const REAL *xr,
                         __global const REAL *xi,
                         __global const REAL *yr,
                         __global const REAL *yi,
                         __global REAL *out,
                         const int out_cols)
{
    const int col = get_global_id(0) * VW;
    const int row0 = get_global_id(1) * RB;
    const int tile = (row0 / TILE_ROWS) * n_tiles_x + col / TILE_COLS;
    const realv colv = (realv)((REAL)col) + LANE_OFFSETS;

    realv acc_r[RB], acc_i[RB];
    for (int k = 0; k < RB; ++k) {
        acc_r[k] = (realv)(0);
        acc_i[k] = (realv)(0);
    }

    const int first = tile_start[tile];
    const int last = tile_start[tile + 1];
    for (int t = first; t < last; ++t) {
        const int e = tile_list[t];
        const int4 win = em_win[e];
        const int2 off = em_off[e];
        const real4 ell = em_mask[e];

        /* footprint ellipse, with a weight falling linearly in rho^2 to 0 at its edge so that a
           pixel's weight does not jump with the rounding of rho (float and double agree) */
        REAL dy2[RB];
        REAL nearest = (REAL)2;
        for (int k = 0; k < RB; ++k) {
            const REAL dy = (REAL)(row0 + k) - ell.y;
            dy2[k] = dy * dy * ell.w;
            nearest = fmin(nearest, dy2[k]);
        }
        if (nearest >= (REAL)1)
            continue;
        const realv dc = colv - (realv)(ell.x);
        const realv dc2 = dc * dc * (realv)(ell.z);

        /* RB rows share each load of the column factors: register blocking as in a GEMM */
        const int jx = col - win.x;
        const int jy = row0 - win.y;
        realv fr[RB], fi[RB];
        for (int k = 0; k < RB; ++k) {
            fr[k] = (realv)(0);
            fi[k] = (realv)(0);
        }
        #pragma unroll
        for (int l = 0; l < NTERMS; ++l) {
            const realv ar = VLOAD(xr + off.x + l * win.z + jx);
            const realv ai = VLOAD(xi + off.x + l * win.z + jx);
            for (int k = 0; k < RB; ++k) {
                const REAL br = yr[off.y + l * win.w + jy + k];
                const REAL bi = yi[off.y + l * win.w + jy + k];
                fr[k] += ar * br - ai * bi;
                fi[k] += ar * bi + ai * br;
            }
        }
        for (int k = 0; k < RB; ++k) {
            const realv keep = clamp(((realv)(1) - dc2 - (realv)(dy2[k])) * (realv)(INV_TAPER),
                                     (realv)(0), (realv)(1));
            const realv wr = keep * fr[k];
            const realv wi = keep * fi[k];
#if MODE == 3
            acc_r[k] += wr * wr + wi * wi;
#elif MODE == 4
            acc_r[k] += sqrt(wr * wr + wi * wi);
#else
            acc_r[k] += wr;
            acc_i[k] += wi;
#endif
        }
    }

    for (int k = 0; k < RB; ++k) {
        const int base = (row0 + k) * out_cols + col;
#if MODE == 0
        VSTORE(acc_r[k] * acc_r[k] + acc_i[k] * acc_i[k], out + base);
#elif MODE == 1
        VSTORE(sqrt(acc_r[k] * acc_r[k] + acc_i[k] * acc_i[k]), out + base);
#elif MODE == 2
        /* interleaved complex output */
        REAL tr[VW], ti[VW];
        VSTORE(acc_r[k], tr);
        VSTORE(acc_i[k], ti);
        for (int j = 0; j < VW; ++j) {
            out[2 * (base + j)] = tr[j];
            out[2 * (base + j) + 1] = ti[j];
        }
#else
        VSTORE(acc_r[k], out + base);
#endif
    }
}
