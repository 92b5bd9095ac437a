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
 *   TILE_ROWS  tile height in pixels
 *   TILE_COLS  tile width in pixels (a multiple of VW)
 *   MODE       0 intensity |sum f|^2, 1 modulus |sum f|, 2 field sum f (REAL2 out),
 *              3 incoherent intensity sum |f|^2, 4 incoherent modulus sum |f|
 *
 * Kernel accumulate, NDRange (padded_cols / VW, padded_rows), work-group (TILE_COLS / VW, TILE_ROWS):
 *   n_tiles_x   int          tiles per row of tiles
 *   tile_start  int[T + 1]   CSR offsets into tile_list
 *   tile_list   int[]        emitter indices, per tile
 *   em_win      int4[E]      (col0, row0, ncols, nrows) of the emitter's table window
 *   em_off      int2[E]      offsets of the emitter's X and Y tables (X: NTERMS * ncols, Y: NTERMS * nrows)
 *   em_mask     REAL4[E]     footprint ellipse: (centre col, centre row, radius cols, radius rows)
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
#define VLOAD(p) CAT(vload, VW)(0, p)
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
    const int row = get_global_id(1);
    const int tile = (row / TILE_ROWS) * n_tiles_x + col / TILE_COLS;
    const realv colv = (realv)((REAL)col) + LANE_OFFSETS;

    realv acc_r = (realv)(0);
    realv acc_i = (realv)(0);

    const int first = tile_start[tile];
    const int last = tile_start[tile + 1];
    for (int t = first; t < last; ++t) {
        const int e = tile_list[t];
        const int4 win = em_win[e];
        const int2 off = em_off[e];
        const real4 ell = em_mask[e];

        /* half-width of the footprint ellipse on this row; rows outside give a negative value */
        const REAL dy = ((REAL)row - ell.y) / ell.w;
        const REAL hw2 = ell.z * ell.z * ((REAL)1 - dy * dy);
        if (hw2 < (REAL)0)
            continue;
        const realv dc = colv - (realv)(ell.x);
        const realv keep = select((realv)(0), (realv)(1), isless(dc * dc, (realv)(hw2)));

        const int jx = col - win.x;
        const int jy = row - win.y;
        realv fr = (realv)(0);
        realv fi = (realv)(0);
        #pragma unroll
        for (int l = 0; l < NTERMS; ++l) {
            const realv ar = VLOAD(xr + off.x + l * win.z + jx);
            const realv ai = VLOAD(xi + off.x + l * win.z + jx);
            const REAL br = yr[off.y + l * win.w + jy];
            const REAL bi = yi[off.y + l * win.w + jy];
            fr += ar * br - ai * bi;
            fi += ar * bi + ai * br;
        }
#if MODE == 3
        acc_r += keep * (fr * fr + fi * fi);
#elif MODE == 4
        acc_r += keep * sqrt(fr * fr + fi * fi);
#else
        acc_r += keep * fr;
        acc_i += keep * fi;
#endif
    }

    const int base = row * out_cols + col;
#if MODE == 0
    VSTORE(acc_r * acc_r + acc_i * acc_i, out + base);
#elif MODE == 1
    VSTORE(sqrt(acc_r * acc_r + acc_i * acc_i), out + base);
#elif MODE == 2
    /* interleaved complex output */
    REAL tr[VW], ti[VW];
    VSTORE(acc_r, tr);
    VSTORE(acc_i, ti);
    for (int k = 0; k < VW; ++k) {
        out[2 * (base + k)] = tr[k];
        out[2 * (base + k) + 1] = ti[k];
    }
#else
    VSTORE(acc_r, out + base);
#endif
}
