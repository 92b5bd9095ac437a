"""Emitters to fields to images: the frame renderer (OpenCL, with a float64 numpy reference).

The field of one point emitter of amplitude ``S`` at ``(x1, y1, z)`` on the sensor, through
``M1(z)`` (particle to lens, lens included), the Gaussian-expanded aperture and ``M2`` (lens to
sensor), is the Collins integral in closed form (paper eq. 17-22, numerics.md D.1)::

    E(x2, y2) = -S exp(i phi) / (lambda^2 sqrt(B1x B1y B2x B2y))
                * sum_l A_l sqrt(pi/ax_l) exp(-k^2 ux^2 / (4 ax_l)) sqrt(pi/ay_l) exp(-k^2 uy^2 / (4 ay_l))
    ux = x1 / B1x + x2 / B2x,   ax_l = B_l / a^2 - (i k / 2) Btot_x / (B1x B2x)   (same for y)
    phi = k n_medium z + k (A1x x1^2 / B1x + A1y y1^2 / B1y) / 2

so each emitter is a rank-L sum of outer products of 1-D factors ``X_l(col) Y_l(row)``. The phase
common to all emitters (``k`` times the on-axis optical path to the focal plane, ~1e6 rad) is
dropped; the rest is reduced modulo 2 pi in float64 before anything is rounded. The quadratic
phase ``k D2 r2^2 / (2 B2)`` is common to all emitters and cancels in every intensity mode; it is
applied to ``mode="field"`` only.

Values: the field is scaled by the pixel pitch, so ``"intensity"`` is the power falling on a
pixel (point-sampled at its centre) in units of ``|S|^2``. ``oversample=s`` samples ``s x s``
points per pixel and averages the intensity, i.e. integrates over a pixel of 100 % fill factor.
Either way fringes above the sensor's Nyquist frequency alias as they would on a real sensor.

Footprint: an emitter only touches the pixels inside the ellipse of radius
``footprint * a |Btot| / B1`` (its geometric PI, plus a relative margin) plus ``margin``
diffraction lengths ``lambda B2 / D_a``; its field is weighted by ``clip((1 - rho^2) / 0.2, 0, 1)``
(``rho`` the normalised ellipse radius), which is 1 out to 0.89 of the ellipse and falls to 0 at
its edge, so no pixel's value jumps with rounding. Both backends apply the same footprint.
"""

import functools
import math

import numpy as np

from . import _cl
from .aperture import _expansion

__all__ = ["render", "render_each", "MODES", "footprints"]

MODES = ("intensity", "modulus", "field", "incoherent_intensity", "incoherent_modulus")
_MODE_CODE = {m: i for i, m in enumerate(MODES)}
_TILE = 16
# the footprint weight falls linearly in rho^2 over this width to 0 at the ellipse's edge
_TAPER = 0.2
# measured on a 2-core AVX-512 CPU with PoCL (bench/render.py): 16-wide float, 8-wide double,
# four tiles per work-group to amortise PoCL's per-group scheduling
_WG_TILES = 4
_RB_CPU = 4


def _number(name, value, lo, hi, integer=False):
    if isinstance(value, (str, bytes)):
        raise ValueError(f"{name} must be a number in [{lo}, {hi}], got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number in [{lo}, {hi}], got {value!r}") from None
    if not (lo <= v <= hi) or (integer and v != int(v)):
        kind = "an integer" if integer else "a number"
        raise ValueError(f"{name} must be {kind} in [{lo}, {hi}], got {value!r}")
    return int(v) if integer else v


def _check_args(mode, precision, oversample, footprint, margin, terms):
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if precision not in ("single", "double"):
        raise ValueError(f"precision must be 'single' or 'double', got {precision!r}")
    oversample = _number("oversample", oversample, 1, 16, integer=True)
    if mode == "field" and oversample != 1:
        raise ValueError("oversample must be 1 for mode='field' (a sensor integrates intensity, not field)")
    footprint = _number("footprint", footprint, 1.0, 4.0)
    margin = _number("margin", margin, 0.0, 100.0)
    _expansion(terms)
    return oversample, footprint, margin


def _region(system, shape, window):
    shape = system._frame_shape(shape)
    if window is None:
        return shape, (0, 0, shape[0], shape[1])
    try:
        values = [float(v) for v in window]
    except (TypeError, ValueError):
        raise ValueError(f"window must be (row0, col0, rows, cols) integers, got {window!r}") from None
    if len(values) != 4 or not all(math.isfinite(v) and v == int(v) for v in values):
        raise ValueError(f"window must be (row0, col0, rows, cols) integers, got {window!r}")
    r0, c0, nr, nc = (int(v) for v in values)
    if nr <= 0 or nc <= 0:
        raise ValueError(f"window rows and cols must be > 0, got {window!r}")
    if r0 < 0 or c0 < 0 or r0 + nr > shape[0] or c0 + nc > shape[1]:
        raise ValueError(f"window {window!r} must lie inside the frame of shape {shape}")
    return shape, (r0, c0, nr, nc)


def footprints(system, emitters, shape=None, footprint=1.25, margin=8.0):
    """Centre and radii of every emitter's footprint ellipse, in pixel coordinates of the frame.

    Parameters
    ----------
    system : OpticalSystem
    emitters : Emitters
    shape : (int, int), optional
        Frame shape (rows, cols); the sensor's by default.
    footprint, margin : float
        As in :func:`render`.

    Returns
    -------
    col, row, radius_col, radius_row : ndarray of shape (E,), pixels
    """
    return _footprints(system, emitters, system._paraxial(emitters.z), shape, footprint, margin)


def _footprints(system, emitters, paraxial, shape, footprint, margin):
    """:func:`footprints` with ``system._paraxial(emitters.z)`` at hand."""
    b1, btx, bty = paraxial
    a = 0.5 * system.aperture_diameter
    extra = margin * system.wavelength * system.sensor_distance / system.aperture_diameter + system.pixel_pitch
    col, row = system._pixels(emitters.x, emitters.y, b1, shape)
    rc = (footprint * a * np.abs(btx) / b1 + extra) / system.pixel_pitch
    rr = (footprint * a * np.abs(bty) / b1 + extra) / system.pixel_pitch
    return col, row, rc, rr


class _Geometry:
    """Per-emitter closed-form quantities on the (oversampled) grid of one region, float64."""

    def __init__(self, system, em, shape, region, oversample, terms, footprint, margin):
        s = oversample
        r0, c0, nr, nc = region
        self.shape_fine = (nr * s, nc * s)
        paraxial = system._paraxial(em.z)
        col, row, rc, rr = _footprints(system, em, paraxial, shape, footprint, margin)
        # emitter centres and radii in fine-grid indices of the region
        self.cc = (col - c0 + 0.5) * s - 0.5
        self.rc = (row - r0 + 0.5) * s - 0.5
        self.rad_c = rc * s
        self.rad_r = rr * s
        keep = ((self.cc + self.rad_c >= 0) & (self.cc - self.rad_c <= nc * s - 1)
                & (self.rc + self.rad_r >= 0) & (self.rc - self.rad_r <= nr * s - 1))
        self.index = np.nonzero(keep)[0]
        every = self.index.size == keep.size
        if not every:
            for name in ("cc", "rc", "rad_c", "rad_r"):
                setattr(self, name, getattr(self, name)[keep])

        lam = system.wavelength
        k = 2 * np.pi / lam
        a2 = (0.5 * system.aperture_diameter) ** 2
        A, B = _expansion(terms)
        # one particle's window keeps every emitter: no copies then
        x1, y1, z, amplitude = (v if every else v[keep] for v in (em.x, em.y, em.z, em.amplitude))
        b2 = system.sensor_distance
        # A_1 = 1 for the thin lens (OpticalSystem._paraxial)
        b1, btx, bty = (v if every else v[keep] for v in paraxial)
        phase = np.mod(k * system.n_medium * z + 0.5 * k * (x1 ** 2 + y1 ** 2) / b1, 2 * np.pi)
        pref = -amplitude * np.exp(1j * phase) * system.pixel_pitch / (lam ** 2 * b1 * b2)
        ax = B[None, :] / a2 - 0.5j * k * (btx / (b1 * b2))[:, None]
        ay = B[None, :] / a2 - 0.5j * k * (bty / (b1 * b2))[:, None]
        # sensor coordinate of fine sample j: x2 = x2_0 + j * dx
        sgn = system.sensor_sign()
        cax, rax = system.axis_pixel(shape)
        pitch = system.pixel_pitch
        dx = sgn * pitch / s
        x2_0 = sgn * pitch * (c0 - 0.5 + 0.5 / s - cax)
        y2_0 = sgn * pitch * (r0 - 0.5 + 0.5 / s - rax)
        self.x_c = (A[None, :] * pref[:, None]) * np.sqrt(np.pi / ax)
        self.x_q = k ** 2 / (4 * ax)
        self.x_u0 = x1 / b1 + x2_0 / b2
        self.y_c = np.sqrt(np.pi / ay)
        self.y_q = k ** 2 / (4 * ay)
        self.y_u0 = y1 / b1 + y2_0 / b2
        self.du = dx / b2
        self.field_phase = (k * 0.5 / b2 * system.m2("x")[1, 1], x2_0, y2_0, dx)

    def __len__(self):
        return self.index.size


def abs2(z):
    """``z.real ** 2 + z.imag ** 2`` of a complex array, rounded the same, in one pass per term:
    numpy's ``**`` on the strided ``.real`` and ``.imag`` views is several times slower.

    Parameters
    ----------
    z : ndarray of shape (...), complex
        Fields (any unit u).

    Returns
    -------
    ndarray of shape (...), float64
        Their squared moduli (u^2).
    """
    out = np.multiply(z.real, z.real)
    out += np.multiply(z.imag, z.imag)
    return out


def _table(c, q, u0, du, j0, n, phase=None):
    """c * exp(-q (u0 + du (j0 + j))^2) for j < n, times ``phase`` (n,) if given; c, q of shape
    (L,) -> (L, n) complex128."""
    u = u0 + du * (j0 + np.arange(n))
    t = np.multiply(q[:, None], -(u * u))
    np.exp(t, out=t)
    t *= c[:, None]
    if phase is not None:
        t *= phase
    return t


def _footprint_weight(cols, b, cc, rad_c):
    """1 inside the footprint ellipse, falling linearly in rho^2 to 0 at its edge.

    ``b`` is the rows' part of rho^2 divided by the taper width, a column (rows, 1).
    """
    # the columns' part is 1-D: one subtraction and one clip pass over the footprint
    w = np.subtract(((1.0 - ((cols - cc) / rad_c) ** 2) / _TAPER)[None, :], b)
    return np.clip(w, 0.0, 1.0, out=w)


def _render_numpy(geo, mode, groups=None, n_groups=1):
    """The float64 reference: (rows, cols), or (n_groups, rows, cols) with emitter ``e`` of
    ``geo`` added to image ``groups[e]``; for ``"field"`` with the field phase applied."""
    nrf, ncf = geo.shape_fine
    coherent = mode in ("intensity", "modulus", "field")
    dtype = np.complex128 if coherent else np.float64
    acc = np.zeros((nrf, ncf) if groups is None else (n_groups, nrf, ncf), dtype)
    # the quadratic field phase is separable: it goes into the 1-D row and column factors
    ey, ex = _field_phase_factors(*geo.field_phase, nrf, ncf) if mode == "field" else (None, None)
    rows_key = Y = b = None
    for e in range(len(geo)):
        c_lo = max(0, int(np.ceil(geo.cc[e] - geo.rad_c[e])))
        c_hi = min(ncf, int(np.floor(geo.cc[e] + geo.rad_c[e])) + 1)
        r_lo = max(0, int(np.ceil(geo.rc[e] - geo.rad_r[e])))
        r_hi = min(nrf, int(np.floor(geo.rc[e] + geo.rad_r[e])) + 1)
        if c_hi <= c_lo or r_hi <= r_lo:
            continue
        X = _table(geo.x_c[e], geo.x_q[e], geo.x_u0[e], geo.du, c_lo, c_hi - c_lo,
                   None if ex is None else ex[c_lo:c_hi])
        # a particle's glare points differ only in x: they share the row factors and the rows' weight
        key = (r_lo, r_hi, geo.y_u0[e], geo.rc[e], geo.rad_r[e], geo.y_c[e].tobytes(), geo.y_q[e].tobytes())
        if key != rows_key:
            rows_key = key
            Y = _table(geo.y_c[e], geo.y_q[e], geo.y_u0[e], geo.du, r_lo, r_hi - r_lo,
                       None if ey is None else ey[r_lo:r_hi]).T
            b = (((np.arange(r_lo, r_hi, dtype=np.float64) - geo.rc[e]) / geo.rad_r[e]) ** 2 / _TAPER)[:, None]
        f = Y @ X
        f *= _footprint_weight(np.arange(c_lo, c_hi, dtype=np.float64), b, geo.cc[e], geo.rad_c[e])
        view = (acc if groups is None else acc[groups[e]])[r_lo:r_hi, c_lo:c_hi]
        if coherent:
            view += f
        elif mode == "incoherent_intensity":
            view += abs2(f)
        else:
            view += np.abs(f)
    if mode == "intensity":
        return abs2(acc)
    if mode == "modulus":
        return np.abs(acc)
    return acc


def _csr_tiles(col0, row0, ncols, nrows, geo, n_tiles_x):
    """Tiles each emitter's window covers and its footprint touches, as CSR lists per tile."""
    tx0, ty0 = col0 // _TILE, row0 // _TILE
    ntx, nty = ncols // _TILE, nrows // _TILE
    counts = ntx * nty
    e_of = np.repeat(np.arange(counts.size), counts)
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    tx = tx0[e_of] + local % ntx[e_of]
    ty = ty0[e_of] + local // ntx[e_of]
    # nearest point of the tile to the ellipse centre decides whether the footprint reaches it
    near_c = np.clip(geo.cc[e_of], tx * _TILE, tx * _TILE + _TILE - 1)
    near_r = np.clip(geo.rc[e_of], ty * _TILE, ty * _TILE + _TILE - 1)
    dist = ((near_c - geo.cc[e_of]) / geo.rad_c[e_of]) ** 2 + ((near_r - geo.rc[e_of]) / geo.rad_r[e_of]) ** 2
    hit = dist < 1.0
    tiles = (ty * n_tiles_x + tx)[hit]
    emit = e_of[hit]
    order = np.argsort(tiles, kind="stable")
    return tiles[order], emit[order].astype(np.int32)


def _render_opencl(geo, mode, precision, queue, terms, fast_math):
    import pyopencl as cl

    nrf, ncf = geo.shape_fine
    n_tiles_x = -(-ncf // (_TILE * _WG_TILES)) * _WG_TILES
    n_tiles_y = -(-nrf // _TILE)
    pad_c, pad_r = n_tiles_x * _TILE, n_tiles_y * _TILE
    real = np.float32 if precision == "single" else np.float64
    real_name = "float" if precision == "single" else "double"
    is_cpu = bool(queue.device.type & cl.device_type.CPU)
    vw = (16 if precision == "single" else 8) if is_cpu else 1
    out_dtype = np.dtype(real) if mode != "field" else np.dtype((real, 2))
    ctx = queue.context
    mf = cl.mem_flags
    out = np.zeros((pad_r, pad_c), out_dtype)
    if len(geo) == 0:
        return _finish(out[:nrf, :ncf], mode)

    lo_c = np.clip(np.floor(geo.cc - geo.rad_c), 0, pad_c - 1).astype(np.int64) // _TILE * _TILE
    hi_c = (np.clip(np.floor(geo.cc + geo.rad_c), 0, pad_c - 1).astype(np.int64) // _TILE + 1) * _TILE
    lo_r = np.clip(np.floor(geo.rc - geo.rad_r), 0, pad_r - 1).astype(np.int64) // _TILE * _TILE
    hi_r = (np.clip(np.floor(geo.rc + geo.rad_r), 0, pad_r - 1).astype(np.int64) // _TILE + 1) * _TILE
    ncols, nrows = hi_c - lo_c, hi_r - lo_r
    tiles, tile_list = _csr_tiles(lo_c, lo_r, ncols, nrows, geo, n_tiles_x)
    tile_start = np.zeros(n_tiles_x * n_tiles_y + 1, np.int32)
    np.cumsum(np.bincount(tiles, minlength=n_tiles_x * n_tiles_y), out=tile_start[1:])

    L = geo.x_c.shape[1]
    xlen = np.repeat(ncols, L)
    ylen = np.repeat(nrows, L)
    xoff = np.concatenate(([0], np.cumsum(xlen)[:-1]))
    yoff = np.concatenate(([0], np.cumsum(ylen)[:-1]))
    # a power-of-two scale keeps the tables near 1 whatever the amplitudes; undone exactly below
    peak = float(np.max(np.abs(geo.x_c)))
    exponent = int(np.round(np.log2(peak))) if peak > 0 else 0
    scale = 2.0 ** exponent
    xr, xi = _tables(queue, real, real_name, geo.x_c / scale, geo.x_q, geo.x_u0, geo.du, lo_c, xlen, xoff)
    yr, yi = _tables(queue, real, real_name, geo.y_c, geo.y_q, geo.y_u0, geo.du, lo_r, ylen, yoff)

    em_win = np.stack([lo_c, lo_r, ncols, nrows], axis=1).astype(np.int32)
    em_off = np.stack([xoff[::L], yoff[::L]], axis=1).astype(np.int32)
    em_mask = np.stack([geo.cc, geo.rc, geo.rad_c ** -2, geo.rad_r ** -2], axis=1).astype(real)
    rb = _RB_CPU if is_cpu else 1
    defines = dict(REAL=real_name, NTERMS=terms, VW=vw, RB=rb, TILE_ROWS=_TILE, TILE_COLS=_TILE,
                   MODE=_MODE_CODE[mode], INV_TAPER=repr(1.0 / _TAPER))
    accumulate = _cl.kernel(queue, "render", "accumulate", defines, fast_math)

    def buf(a):
        return cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(a))

    tl = tile_list if tile_list.size else np.zeros(1, np.int32)
    out_buf = cl.Buffer(ctx, mf.WRITE_ONLY, out.nbytes)
    accumulate(queue, (pad_c // vw, pad_r // rb), (_TILE // vw * _WG_TILES, _TILE // rb),
                   np.int32(n_tiles_x), buf(tile_start), buf(tl), buf(em_win), buf(em_off),
                   buf(em_mask), xr, xi, yr, yi, out_buf, np.int32(pad_c))
    cl.enqueue_copy(queue, out, out_buf)
    power = 2 if mode in ("intensity", "incoherent_intensity") else 1
    return _finish(_unscale(out[:nrf, :ncf], power * exponent, real), mode)


def _unscale(out, exponent, real):
    """Multiply by 2**exponent in place (exact); fail clearly where the result leaves ``real``'s range."""
    if exponent == 0 or out.size == 0:
        return out
    info = np.finfo(real)
    raw = max(float(out.max()), -float(out.min()))
    log_top = np.log2(raw) + exponent if raw > 0 else -np.inf
    if log_top > np.log2(float(info.max)) or (raw > 0 and log_top < np.log2(float(info.tiny)) + 24):
        raise ValueError(
            f"amplitude: the image values (max 2^{log_top:.1f}) leave the range of {info.dtype} "
            f"({info.tiny:.3g} .. {info.max:.3g}); use precision='double' or rescale the amplitudes")
    np.ldexp(out, exponent, out=out)
    return out


def _tables(queue, real, real_name, c, q, u0, du, j0, length, offset):
    """All (emitter, term) rows of one table family, as device buffers (real, imaginary)."""
    import pyopencl as cl

    ctx = queue.context
    mf = cl.mem_flags
    E, L = c.shape
    total = int(length.sum())
    params = np.zeros((E * L, 8))
    params[:, 0] = c.real.ravel()
    params[:, 1] = c.imag.ravel()
    params[:, 2] = q.real.ravel()
    params[:, 3] = q.imag.ravel()
    params[:, 4] = np.repeat(u0 + du * j0, L)
    params[:, 5] = du
    if _cl.has_fp64(queue.device):
        tables = _cl.kernel(queue, "tables", "tables", dict(REAL=real_name))
        tr = cl.Buffer(ctx, mf.READ_WRITE, max(total, 1) * np.dtype(real).itemsize)
        ti = cl.Buffer(ctx, mf.READ_WRITE, max(total, 1) * np.dtype(real).itemsize)
        chunks = length // 16
        chunk_row = np.repeat(np.arange(E * L, dtype=np.int32), chunks)
        chunk_pos = ((np.arange(chunks.sum()) - np.repeat(np.cumsum(chunks) - chunks, chunks)) * 16).astype(np.int32)
        # pad to whole work-groups with copies of chunk 0: they rewrite the same values
        pad = -chunk_row.size % 16
        chunk_row = np.concatenate([chunk_row, np.zeros(pad, np.int32)])
        chunk_pos = np.concatenate([chunk_pos, np.zeros(pad, np.int32)])
        tables(queue, (chunk_row.size,), (16,),
               cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=params),
               cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=chunk_row),
               cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=chunk_pos),
               cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=offset.astype(np.int32)),
               tr, ti)
        return tr, ti
    # no fp64 on the device: the same float64 formula on the host, rounded once
    vals = np.empty(total, np.complex128)
    for r in range(E * L):
        e, l = divmod(r, L)
        vals[offset[r]:offset[r] + length[r]] = _table(
            c[e, l:l + 1], q[e, l:l + 1], u0[e], du, j0[e], int(length[r]))[0]
    tr = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=vals.real.astype(real))
    ti = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=vals.imag.astype(real))
    return tr, ti


def _finish(out, mode):
    if mode == "field":
        return out[..., 0] + 1j * out[..., 1]
    return np.ascontiguousarray(out)


@functools.lru_cache(maxsize=64)
def _field_phase_factors(ck, x2_0, y2_0, dx, nr, nc):
    """Row (nr,) and column (nc,) factors of the quadratic field phase, read-only: a fit renders
    one window tens of thousands of times."""
    # separable: one complex exponential per row and per column, not per pixel
    ey = np.exp(1j * np.mod(ck * (y2_0 + dx * np.arange(nr)) ** 2, 2 * np.pi))
    ex = np.exp(1j * np.mod(ck * (x2_0 + dx * np.arange(nc)) ** 2, 2 * np.pi))
    ey.setflags(write=False)
    ex.setflags(write=False)
    return ey, ex


def _apply_field_phase(field, geo):
    """``field`` (..., rows, cols) times the quadratic phase common to all emitters."""
    ey, ex = _field_phase_factors(*geo.field_phase, *field.shape[-2:])
    out = field * ey[:, None]
    out *= ex
    return out


def _prepare(system, scene, shape, mode, precision, window, oversample, terms, footprint, margin, backend):
    """Checked arguments of :func:`render` and :func:`render_each`: (oversample, footprint,
    margin, frame shape, region, the scene's emitters)."""
    oversample, footprint, margin = _check_args(mode, precision, oversample, footprint, margin, terms)
    if backend not in (None, "opencl", "numpy"):
        raise ValueError(f"backend must be None, 'opencl' or 'numpy', got {backend!r}")
    if not hasattr(scene, "emitters"):
        raise ValueError(f"scene must be Tracers, Particles or Emitters, got {type(scene).__name__}")
    shape, region = _region(system, shape, window)
    return int(oversample), footprint, margin, shape, region, scene.emitters(system)


def _use_opencl(backend):
    return backend == "opencl" or (backend is None and _cl.opencl_enabled())


def render(system, scene, shape=None, *, mode="intensity", precision="single", queue=None,
           window=None, oversample=1, terms=10, footprint=1.25, margin=8.0, backend=None,
           fast_math=False, groups=None):
    """Render a camera frame (or a window of it) of tracers, particles or raw emitters.

    Parameters
    ----------
    system : OpticalSystem
        The optical set-up.
    scene : Tracers, Particles or Emitters
        What is in front of the camera (SI units).
    shape : (int, int), optional
        Frame shape (rows, cols), centred on the optical axis; the sensor's by default.
    mode : str
        ``"intensity"`` (default) ``|sum of fields|^2``, what a sensor records;
        ``"modulus"`` ``|sum of fields|`` (the paper's eq. 24); ``"field"`` the complex sum;
        ``"incoherent_intensity"`` ``sum |field|^2``; ``"incoherent_modulus"`` ``sum |field|``
        (paper eq. 27 and 31: glare-point images added after taking the modulus, no fringes).
    precision : {"single", "double"}
        Accumulation precision on OpenCL (the 1-D factors' arguments are always formed in
        float64). Single precision holds 1e-4 relative L2 against float64 (measured ~1e-6)
        except where coherent fields cancel: at a residual fraction eps of the incoherent sum its
        relative error is ~6e-7 / eps (absolute error <= 1e-7 of the incoherent sum); use
        "double" for such scenes (docs/accuracy.md). The numpy reference path is float64
        whatever this says.
    queue : pyopencl.CommandQueue, optional
        Device to run on; see :func:`ipicl._cl.get_queue` for the default.
    window : (row0, col0, rows, cols), optional
        Render only this region of the frame (pixels).
    oversample : int
        ``s x s`` samples per pixel, intensity averaged over the pixel (1: point sampling).
    terms : {10, 15}
        Gaussian terms of the aperture expansion.
    footprint : float
        Footprint radius relative to the geometric PI radius, in [1, 4].
    margin : float
        Extra footprint radius in diffraction lengths ``lambda B2 / D_a``.
    backend : {None, "opencl", "numpy"}
        ``None``: OpenCL unless ``IPICL_OPENCL=0``.
    fast_math : bool
        Build the OpenCL kernels with ``-cl-fast-relaxed-math``.
    groups : array_like of int, optional
        Render only the emitters of these groups (particle or tracer indices): per-particle images.

    Returns
    -------
    ndarray of shape (rows, cols)
        float32 (single) or float64 (double, numpy); complex for ``mode="field"``.

    Examples
    --------
    >>> import ipicl
    >>> from ipicl import presets
    >>> s = presets.bubble_tank()
    >>> img = ipicl.render(s, ipicl.Tracers(0.0, 0.0, 4e-3), shape=(128, 128))
    >>> img.shape
    (128, 128)
    """
    oversample, footprint, margin, shape, region, em = _prepare(
        system, scene, shape, mode, precision, window, oversample, terms, footprint, margin, backend)
    if groups is not None:
        wanted = np.atleast_1d(np.asarray(groups))
        if wanted.ndim != 1 or not (np.issubdtype(wanted.dtype, np.integer) or wanted.size == 0):
            raise ValueError(f"groups must be integers (particle or tracer indices), got {groups!r}")
        keep = np.isin(em.group, wanted.astype(np.int64))
        em = type(em)(em.x[keep], em.y[keep], em.z[keep], em.amplitude[keep], em.group[keep])
    geo = _Geometry(system, em, shape, region, oversample, terms, footprint, margin)
    if _use_opencl(backend):
        q = _cl.get_queue(queue)
        img = _render_opencl(geo, mode, precision, q, terms, fast_math)
        if mode == "field":
            img = _apply_field_phase(img, geo)
    else:
        with np.errstate(over="ignore", invalid="ignore"):  # overflow is reported below
            img = _render_numpy(geo, mode)
    return _checked_image(img, oversample)


def _checked_image(img, s):
    """The accumulated image(s) (..., rows s, cols s) as returned: overflow reported, ``s x s``
    samples averaged per pixel."""
    # one pass and no temporaries: a sum is finite only if every value is (or it overflows,
    # which is an overflow of the image too)
    if not np.isfinite(img.sum()):
        raise ValueError("amplitude: the rendered values overflow (|amplitude| too large for the field scale)")
    if s > 1:
        nr, nc = img.shape[-2] // s, img.shape[-1] // s
        img = img.reshape(img.shape[:-2] + (nr, s, nc, s)).mean(axis=(-3, -1))
    return img


def render_each(system, scene, shape=None, *, mode="intensity", window=None, oversample=1, terms=10,
                footprint=1.25, margin=8.0, backend="numpy", precision="single", queue=None, fast_math=False):
    """One image per group (particle, tracer or emitter group) of ``scene``, each alone, at once.

    What :func:`render` with ``groups=[g]`` gives for every group ``g`` in turn, in one call:
    the optimisers' grids and scans evaluate tens to hundreds of candidate particles on one
    window, and one render call each spends more on the glare points and the per-emitter set-up
    than on the fields. On the float64 numpy path (the default) the glare points of all groups
    are found in one vectorised call and the set-up is done once; each emitter is then added to
    its group's image over its own footprint, as in :func:`render`. On OpenCL the glare points
    are found once and each group is one :func:`render` call.

    Parameters
    ----------
    system : OpticalSystem
        The optical set-up.
    scene : Tracers, Particles or Emitters
        ``G`` groups: the particles (tracers) of a Particles (Tracers), or the distinct
        ``group`` values of an Emitters, which must be ``0 .. G-1``.
    shape, window, oversample, terms, footprint, margin, precision, queue, fast_math
        As in :func:`render`.
    mode : str
        One of ``MODES``, as in :func:`render`.
    backend : {"numpy", "opencl", None}
        ``"numpy"`` (default): the batched float64 reference. ``"opencl"``, or ``None`` with
        OpenCL enabled (see :func:`render`): one OpenCL render per group.

    Returns
    -------
    ndarray of shape (G, rows, cols)
        float64 on the numpy path (complex128 for ``mode="field"``), :func:`render`'s dtype on
        OpenCL; image ``g`` is group ``g``'s alone (zero where no emitter of it reaches the
        window).

    Raises
    ------
    ValueError
        As :func:`render`; and if an Emitters' groups are not ``0 .. G-1``.

    Examples
    --------
    >>> import numpy as np
    >>> import ipicl
    >>> from ipicl import presets
    >>> s = presets.bubble_tank()
    >>> p = ipicl.Particles([0.0, 1e-5], 0.0, 4e-3, [80e-6, 90e-6])
    >>> each = ipicl.render_each(s, p, shape=(96, 96))
    >>> one = ipicl.render(s, p, shape=(96, 96), groups=[1], backend="numpy")
    >>> each.shape, bool(np.allclose(each[1], one, rtol=1e-10, atol=0))
    ((2, 96, 96), True)
    """
    oversample, footprint, margin, shape, region, em = _prepare(
        system, scene, shape, mode, precision, window, oversample, terms, footprint, margin, backend)
    if hasattr(scene, "group"):
        n_groups = int(em.group.max()) + 1 if len(em) else 0
        if len(em) and (em.group.min() < 0 or np.unique(em.group).size != n_groups):
            raise ValueError("scene.group must hold the integers 0 .. G-1 (each group at least once)")
    else:
        n_groups = len(scene)
    if _use_opencl(backend):
        kw = dict(mode=mode, precision=precision, queue=queue, window=window, oversample=oversample,
                  terms=terms, footprint=footprint, margin=margin, backend="opencl", fast_math=fast_math)
        # (0, rows, cols) for a scene without groups, as on the numpy path
        return np.array([render(system, em, shape, groups=[g], **kw) for g in range(n_groups)]).reshape(
            (n_groups, region[2], region[3]))
    geo = _Geometry(system, em, shape, region, oversample, terms, footprint, margin)
    with np.errstate(over="ignore", invalid="ignore"):  # overflow is reported below
        img = _render_numpy(geo, mode, em.group[geo.index], n_groups)
    return _checked_image(img, oversample)
