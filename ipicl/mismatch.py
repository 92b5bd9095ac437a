"""Mismatch functionals between simulated and observed particle images (paper section 4.1).

Position: ``P_pos = -SSIM(a * sim + b, obs)``, the SSIM of scikit-image (uniform 7 x 7 window,
sample covariance, K1 = 0.01, K2 = 0.03) with ``data_range`` the observed snippet's range; the
simulated snippet is first fitted to the observed one by least squares in gain ``a >= 0`` and
offset ``b``, because the laser power and the camera's offset are unknown.

Diameter: ``P_dia = -NCC(|F(sim - mean)|, |F(obs - mean)|)``: the zero-normalised (Pearson)
cross-correlation at zero lag of the 2-D Fourier magnitude spectra of the two mean-free snippets,
each zero-padded to ``pad`` times its size. The magnitude spectrum does not move when the
fringes shift, so it measures fringe frequency (the diameter) and not fringe phase.

Residual: ``P_res = |obs - a * sim - b|^2 / |obs - mean(obs)|^2`` with the same least-squares gain
and offset, i.e. 1 - R^2 of the linear fit. For white Gaussian pixel noise it is the negative
log-likelihood up to scale, so its minimum over (x, y, z, d) is the maximum-likelihood estimate and
its differences between candidates are likelihood ratios (``ipicl.fit`` uses both).

Saturation: a camera clips at its full-scale count, so a saturated pixel says only that the
intensity reached it. With a ``saturation`` level, :class:`Saturation` turns a simulated snippet
into what the camera records: gain and offset fitted on the pixels below the level only, then the
result clipped at it (``clip_to_camera``). Every functional then compares like with like, and a
saturated pixel costs only where the model stays below the level there.

Structure: ``residual_structure`` tells a residual of pixel noise from one that holds what the model
does not explain, by the correlation of neighbouring residual pixels in standard errors of white
noise; it needs no noise level, so it holds for clipped and quantised camera frames too.

The SSIM and NCC functionals lie in [-1, 1] (lower is better) and take a batch of simulated snippets,
shape (K, M, N), so a global search or finite differences evaluate many candidates at once.
"""

import numpy as np
from scipy import fft as sp_fft
from scipy import ndimage

from ._saturation import saturation_level
from .render import abs2

__all__ = ["ssim", "position_mismatch", "spectrum", "diameter_mismatch", "fit_gain_offset", "residual_mismatch",
           "residual_structure", "Saturation", "clip_to_camera", "glare_columns", "phase_free_mismatch"]

_K1, _K2, _WIN = 0.01, 0.03, 7


def _as_batch(sim, obs_shape):
    sim = np.asarray(sim, dtype=np.float64)
    single = sim.ndim == 2
    if single:
        sim = sim[None]
    if sim.ndim != 3 or sim.shape[1:] != tuple(obs_shape):
        raise ValueError(f"sim must have shape (M, N) or (K, M, N) with (M, N) = {tuple(obs_shape)}, got {sim.shape}")
    return sim, single


def _check_obs(obs):
    obs = np.asarray(obs, dtype=np.float64)
    if obs.ndim != 2 or min(obs.shape) < _WIN:
        raise ValueError(f"obs must be a 2-D image of at least {_WIN} x {_WIN} pixels, got shape {obs.shape}")
    if not np.all(np.isfinite(obs)):
        raise ValueError("obs must be finite (no NaN or inf pixels)")
    return obs


def ssim(sim, obs, data_range):
    """Mean SSIM of each simulated image against ``obs``, as ``skimage.metrics.structural_similarity``.

    Parameters
    ----------
    sim : ndarray of shape (M, N) or (K, M, N)
    obs : ndarray of shape (M, N)
    data_range : float
        Dynamic range of the images (> 0).

    Returns
    -------
    float or ndarray of shape (K,)

    Examples
    --------
    >>> import numpy as np
    >>> a = np.random.default_rng(0).random((32, 32))
    >>> round(float(ssim(a, a, 1.0)), 6)
    1.0
    """
    obs = _check_obs(obs)
    sim, single = _as_batch(sim, obs.shape)
    if not np.all(np.isfinite(sim)):
        raise ValueError("sim must be finite (no NaN or inf pixels)")
    try:
        if isinstance(data_range, (str, bytes)):
            raise TypeError
        data_range = float(data_range)
    except (TypeError, ValueError):
        raise ValueError(f"data_range must be a finite number > 0, got {data_range!r}") from None
    if not (np.isfinite(data_range) and data_range > 0):
        raise ValueError(f"data_range must be a finite number > 0, got {data_range!r}")
    np_ = _WIN ** 2
    cov_norm = np_ / (np_ - 1.0)
    size = (1, _WIN, _WIN)
    filt = lambda a: ndimage.uniform_filter(a, size=size, mode="reflect")  # noqa: E731
    ux = filt(sim)
    uy = filt(obs[None])
    uxx = filt(sim * sim)
    uyy = filt((obs * obs)[None])
    uxy = filt(sim * obs[None])
    vx = cov_norm * (uxx - ux * ux)
    vy = cov_norm * (uyy - uy * uy)
    vxy = cov_norm * (uxy - ux * uy)
    c1 = (_K1 * data_range) ** 2
    c2 = (_K2 * data_range) ** 2
    num = (2 * ux * uy + c1) * (2 * vxy + c2)
    den = (ux * ux + uy * uy + c1) * (vx + vy + c2)
    # den underflows to 0 only where both windows are (numerically) the same constant: SSIM 1
    s = np.divide(num, den, out=np.ones_like(num), where=den > 0)
    pad = (_WIN - 1) // 2
    out = s[:, pad:-pad, pad:-pad].mean(axis=(1, 2))
    return float(out[0]) if single else out


def fit_gain_offset(sim, obs):
    """Least-squares gain ``a >= 0`` and offset ``b`` so that ``a * sim + b`` matches ``obs``.

    Parameters
    ----------
    sim : ndarray of shape (K, M, N)
    obs : ndarray of shape (M, N)

    Returns
    -------
    a, b : ndarray of shape (K,)
    """
    o = obs.ravel()
    om = o.mean()
    a, sm, _ = _gain(sim.reshape(sim.shape[0], -1), o - om)
    return a, om - a * sm


def _gain(s, o_free):
    """Gain of each row of ``s`` (K, P) against the mean-free observation ``o_free`` (P,):
    (a (K,), the rows' means (K,), the mean-free rows (K, P)).

    The sums are BLAS dot products of mean-free data: as exact as the elementwise means and far
    fewer passes over the snippet (an optimiser evaluates tens of thousands).
    """
    sm = s.mean(axis=1)
    free = s - sm[:, None]
    var = np.einsum("ij,ij->i", free, free)
    cov = free @ o_free
    a = np.where(var > 0, np.maximum(cov, 0) / np.where(var > 0, var, 1), 0.0)
    return a, sm, free


class Saturation:
    """The clipping of an observed snippet's saturated pixels, prepared once for many models.

    Parameters
    ----------
    obs : ndarray of shape (M, N)
        Observed snippet (image units), finite.
    saturation : float
        Level (image units) at and above which the camera clipped a pixel.

    Attributes
    ----------
    saturation : float
    keep : ndarray of shape (M N,), bool
        The pixels below ``saturation``, on which gain and offset are fitted.
    clipped : int
        The number of saturated pixels.

    Raises
    ------
    ValueError
        Where fewer than 49 pixels (a 7 x 7 snippet's worth) lie below ``saturation``, or those
        that do are all equal: then nothing fixes the gain.

    Examples
    --------
    >>> import numpy as np
    >>> sim = np.add.outer(np.arange(10.0), np.arange(10.0))
    >>> obs = np.minimum(2 * sim + 1, 30.0)
    >>> sat = Saturation(obs, 30.0)
    >>> sat.clipped, bool(np.allclose(sat(sim), obs))
    (10, True)
    """

    def __init__(self, obs, saturation):
        obs = _check_obs(obs)
        self.saturation = saturation_level(saturation)
        flat = obs.ravel()
        self.keep = flat < self.saturation
        self.clipped = int(flat.size - self.keep.sum())
        below = flat[self.keep]
        if below.size < 49 or below.max() == below.min():
            raise ValueError(f"only {below.size} of the snippet's {flat.size} pixels lie below saturation "
                             f"{self.saturation!r} (image units), and they must be at least 49 and not all equal "
                             "to fix the gain: raise saturation to the camera's full-scale level, or leave it None")
        self._mean = float(below.mean())
        self._free = below - self._mean

    @classmethod
    def of(cls, obs, saturation):
        """The clipping of ``obs`` (M, N) at ``saturation`` (image units), or None where the level
        is None or no pixel of ``obs`` reaches it: there is then nothing to clip."""
        if saturation is None or not np.max(obs) >= saturation:
            return None
        return cls(obs, saturation)

    def __call__(self, sim):
        """The camera's image of simulated snippet(s) ``sim`` ((M, N) or (K, M, N)), of the same
        shape: ``min(a sim + b, saturation)``, ``a >= 0`` and ``b`` fitted by least squares on
        :attr:`keep`, each snippet its own."""
        flat = sim.reshape(-1, self.keep.size)
        a, sm, _ = _gain(flat[:, self.keep], self._free)
        out = flat * a[:, None]
        out += (self._mean - a * sm)[:, None]
        np.minimum(out, self.saturation, out=out)
        return out.reshape(sim.shape)


def clip_to_camera(sim, obs, saturation):
    """Simulated snippet(s) as a camera that clips at ``saturation`` records them (:class:`Saturation`).

    Parameters
    ----------
    sim : ndarray of shape (M, N) or (K, M, N)
        Simulated snippet(s) (any scale).
    obs : ndarray of shape (M, N)
        Observed snippet (image units).
    saturation : float
        The camera's saturation level (image units): pixels of ``obs`` at or above it are clipped.

    Returns
    -------
    ndarray of the shape of ``sim``
        ``min(a sim + b, saturation)`` with the gain ``a >= 0`` and offset ``b`` fitted on the
        pixels of ``obs`` below ``saturation``.

    Examples
    --------
    >>> import numpy as np
    >>> sim = np.add.outer(np.arange(10.0), np.arange(10.0))
    >>> float(clip_to_camera(sim, np.minimum(3 * sim, 40.0), 40.0).max())
    40.0
    """
    obs = _check_obs(obs)
    sim, single = _as_batch(sim, obs.shape)
    if not np.all(np.isfinite(sim)):
        raise ValueError("sim must be finite (no NaN or inf pixels)")
    out = Saturation(obs, saturation)(sim)
    return out[0] if single else out


def position_mismatch(sim, obs):
    """``-SSIM`` between the gain/offset-fitted simulated snippet(s) and the observed one.

    Parameters
    ----------
    sim : ndarray of shape (M, N) or (K, M, N)
        Simulated snippet(s), e.g. the no-interference image (paper eq. 27).
    obs : ndarray of shape (M, N)
        Observed snippet.

    Returns
    -------
    float or ndarray of shape (K,), in [-1, 1]; 0 for a constant observed snippet.

    Examples
    --------
    >>> import numpy as np
    >>> obs = np.random.default_rng(1).random((20, 20))
    >>> round(float(position_mismatch(3 * obs + 2, obs)), 6)
    -1.0
    """
    obs = _check_obs(obs)
    sim, single = _as_batch(sim, obs.shape)
    rng = float(obs.max() - obs.min())
    if rng == 0:
        out = np.zeros(sim.shape[0])
    else:
        a, b = fit_gain_offset(sim, obs)
        out = -ssim(a[:, None, None] * sim + b[:, None, None], obs, rng)
        out = np.atleast_1d(out)
    out = np.where(np.isfinite(out), out, 0.0)
    return float(out[0]) if single else out


def residual_mismatch(sim, obs):
    """Least-squares residual of the gain/offset-fitted simulated snippet(s), relative to ``obs``.

    Parameters
    ----------
    sim : ndarray of shape (M, N) or (K, M, N)
        Simulated snippet(s), normally the image with interference.
    obs : ndarray of shape (M, N)
        Observed snippet.

    Returns
    -------
    float or ndarray of shape (K,), in [0, 1]: ``1 - R^2``; 1 for a constant observed snippet.

    Examples
    --------
    >>> import numpy as np
    >>> obs = np.random.default_rng(1).random((20, 20))
    >>> round(float(residual_mismatch(3 * obs + 2, obs)), 12)
    0.0
    >>> float(residual_mismatch(np.ones((20, 20)), obs))
    1.0
    """
    obs = _check_obs(obs)
    sim, single = _as_batch(sim, obs.shape)
    if not np.all(np.isfinite(sim)):
        raise ValueError("sim must be finite (no NaN or inf pixels)")
    out = _residual(sim, ObservedSnippet(obs))
    return float(out[0]) if single else out


class ObservedSnippet:
    """An observed snippet with what :func:`residual_mismatch` needs of it, computed once.

    Objective functions evaluate one snippet tens of thousands of times: its checks, mean and
    total sum of squares are not repeated per evaluation.

    Parameters
    ----------
    obs : ndarray of shape (M, N)
        Observed snippet (image units), finite, at least 7 x 7 pixels.

    Attributes
    ----------
    obs : ndarray of shape (M, N), float64
    free : ndarray of shape (M N,)
        The snippet minus its mean, flattened.
    total : float
        Sum of squares of ``free``.

    Examples
    --------
    >>> import numpy as np
    >>> snip = ObservedSnippet(np.arange(64.0).reshape(8, 8))
    >>> float(snip.total) == float(((np.arange(64.0) - 31.5) ** 2).sum())
    True
    """

    def __init__(self, obs):
        self.obs = _check_obs(obs)
        self.free = (self.obs - self.obs.mean()).ravel()
        # summed as _residual sums: a model that explains nothing gives exactly 1
        self.total = float(np.einsum("i,i->", self.free, self.free))


def _residual(sim, snip):
    """:func:`residual_mismatch` of finite ``sim`` (K, M, N) against a prepared snippet: (K,)."""
    if snip.total == 0:
        return np.ones(sim.shape[0])
    r = _residual_rows(sim, snip)
    return np.einsum("ij,ij->i", r, r) / snip.total


def _residual_rows(sim, snip):
    """``obs - (a sim + b)`` of each of ``sim`` (K, M, N), gain and offset fitted: (K, M N)."""
    a, _, r = _gain(sim.reshape(sim.shape[0], -1), snip.free)
    # obs - (a sim + b) = obs_free - a sim_free, in the mean-free rows' buffer
    r *= -a[:, None]
    r += snip.free
    return r


def residual_structure(residual):
    """Lag-1 correlation of a residual image, in standard errors of white pixel noise.

    The correlation of neighbouring pixels of ``obs - a sim - b`` along the rows and along the
    columns, each times the square root of its number of pixel pairs, the larger in magnitude:
    about ``|N(0, 1)|`` where the model explains the snippet to its pixel noise, whatever that
    noise's level, clipping or quantisation; large where the residual holds structure the model
    does not explain (a background gradient, saturated pixels, a wrong optical system, an
    unmodelled neighbour), and for a noise-free frame, whose residual is all structure.

    Parameters
    ----------
    residual : ndarray of shape (M, N)
        Residual image (image units), finite.

    Returns
    -------
    float
        ``max(|rho_x| sqrt(n_x), |rho_y| sqrt(n_y))`` (standard errors, >= 0); 0 for a residual
        that is constant.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> bool(residual_structure(rng.normal(size=(100, 100))) < 4)
    True
    >>> ramp = np.add.outer(np.arange(100.0), np.arange(100.0)) / 100
    >>> bool(residual_structure(ramp + rng.normal(size=(100, 100))) > 10)
    True
    """
    r = np.asarray(residual, dtype=np.float64)
    if r.ndim != 2 or min(r.shape) < 2:
        raise ValueError(f"residual must be a 2-D image of at least 2 x 2 pixels, got shape {r.shape}")
    if not np.all(np.isfinite(r)):
        raise ValueError("residual must be finite (no NaN or inf pixels)")
    r = r - r.mean()
    total = float(np.einsum("ij,ij->", r, r))
    if total == 0:
        return 0.0
    along_rows = float(np.einsum("ij,ij->", r[:, 1:], r[:, :-1])) / total
    along_cols = float(np.einsum("ij,ij->", r[1:], r[:-1])) / total
    return float(max(abs(along_rows) * np.sqrt(r[:, 1:].size), abs(along_cols) * np.sqrt(r[1:].size)))


def spectrum(img, pad=2):
    """Fourier magnitude spectrum of the mean-free image(s), zero-padded ``pad`` times.

    Parameters
    ----------
    img : ndarray of shape (M, N) or (K, M, N)
    pad : int
        Zero-padding factor, >= 1.

    Returns
    -------
    ndarray of shape (pad * M, pad * N // 2 + 1) or (K, ...): the real-FFT half plane.
    """
    if int(pad) != pad or pad < 1:
        raise ValueError(f"pad must be an integer >= 1, got {pad!r}")
    img = np.asarray(img, dtype=np.float64)
    free = img - img.mean(axis=(-2, -1), keepdims=True)
    shape = (int(pad) * img.shape[-2], int(pad) * img.shape[-1])
    return np.abs(np.fft.rfft2(free, s=shape))


def _pearson(spec, ref):
    s = spec.reshape(spec.shape[0], -1)
    r = ref.ravel()
    s = s - s.mean(axis=1, keepdims=True)
    r = r - r.mean()
    den = np.sqrt((s * s).sum(axis=1) * (r * r).sum())
    return np.where(den > 0, (s @ r) / np.where(den > 0, den, 1), 0.0)


def diameter_mismatch(sim, obs, pad=2, obs_spectrum=None):
    """``-NCC`` of the Fourier magnitude spectra of simulated and observed snippets (paper eq. 29).

    Parameters
    ----------
    sim : ndarray of shape (M, N) or (K, M, N)
        Simulated snippet(s) with interference (the camera image model).
    obs : ndarray of shape (M, N)
        Observed snippet.
    pad : int
        Zero-padding factor (the paper used 2).
    obs_spectrum : ndarray, optional
        ``spectrum(obs, pad)``, to reuse it across calls.

    Returns
    -------
    float or ndarray of shape (K,), in [-1, 1]

    Examples
    --------
    >>> import numpy as np
    >>> cols = np.arange(40)
    >>> obs = np.tile(1 + np.cos(0.9 * cols), (40, 1))
    >>> shifted = np.tile(1 + np.cos(0.9 * cols + 1.0), (40, 1))
    >>> float(diameter_mismatch(shifted, obs)) < -0.9   # fringe phase does not matter
    True
    """
    obs = _check_obs(obs)
    sim, single = _as_batch(sim, obs.shape)
    ref = spectrum(obs, pad) if obs_spectrum is None else obs_spectrum
    out = -_pearson(spectrum(sim, pad), ref)
    out = np.where(np.isfinite(out), out, 0.0)
    return float(out[0]) if single else out


def glare_columns(fields):
    """Images whose linear combinations are the particle's image for any glare-point phases.

    ``|sum_k a_k f_k|^2 = sum_k |a_k|^2 |f_k|^2 + sum_{k<l} 2 Re(a_k a_l* f_k f_l*)``: with the
    glare points' relative amplitudes as modelled, the first term is one image and each pair's
    cross term a combination of ``Re(f_k f_l*)`` and ``Im(f_k f_l*)`` with the pair's relative
    phase in its coefficients.

    Parameters
    ----------
    fields : ndarray of shape (..., K, M, N), complex
        The field of each glare point on the snippet (a leading batch of candidates allowed).

    Returns
    -------
    ndarray of shape (..., 1 + K (K - 1), M, N)
        ``sum_k |f_k|^2``, then ``Re`` and ``Im`` of ``f_k f_l*`` for each pair k < l.
    """
    fields = np.asarray(fields)
    k = fields.shape[-3]
    cols = np.empty(fields.shape[:-3] + (1 + k * (k - 1),) + fields.shape[-2:])
    cols[..., 0, :, :] = abs2(fields).sum(axis=-3)
    j = 1
    for a in range(k):
        for b in range(a + 1, k):
            prod = fields[..., a, :, :] * np.conj(fields[..., b, :, :])
            cols[..., j, :, :], cols[..., j + 1, :, :] = prod.real, prod.imag
            j += 2
    return cols


def phase_free_mismatch(fields, obs, fixed=None, shift=0, keep=None):
    """Least-squares residual with the glare points' relative phases free, over integer shifts.

    The model of the observed intensity snippet is ``c . glare_columns(fields)`` moved by an
    integer shift ``(dy, dx)``, plus ``e . fixed`` (images that do not move: the other particles'
    own fringes) and an offset, with every coefficient fitted by least squares. The glare points'
    relative phase turns by 2 pi per fringe-phase period of d (0.36 um for the bubble preset),
    so the plain residual has a minimum every period and no slope between them; with the phase
    free, what is left is the fringe *frequency*, the PI's size and its place: a likelihood
    (profiled over the phase) that varies on the scale of microns in d, for a global search.
    The shifts cover the box's uncertainty without rendering again: their correlations are
    computed by FFT (zero-padded, no wrap-around; a column is taken as zero outside the window).
    A batch of candidates shares the observed and fixed images' transforms.

    Parameters
    ----------
    fields : ndarray of shape (K, M, N) or (B, K, M, N), complex
        Each glare point's field on the snippet, the particle at the unshifted position; or a
        batch of B candidates with the same number K of glare points.
    obs : ndarray of shape (M, N)
        Observed snippet, intensity-like (a camera image, or the square of a modulus).
    fixed : ndarray of shape (L, M, N), optional
        Images that are not shifted (e.g. the other particles' own-fringe images).
    shift : int
        Largest shift (pixels) tried along each axis, >= 0.
    keep : ndarray of shape (M, N), bool, optional
        The pixels the fit is made on (e.g. those below a camera's saturation, :class:`Saturation`);
        all by default. The residual is then that of those pixels, relative to their own variance.

    Returns
    -------
    (residual, dy, dx)
        The smallest ``|obs - model|^2 / |obs - mean(obs)|^2`` (in [0, 1]; 1 for a constant
        snippet) and the shift (rows, columns) of the particle's image that gives it: floats
        and ints, or arrays of shape (B,) for a batch.

    Examples
    --------
    >>> import numpy as np
    >>> x = np.arange(48.0)
    >>> disc = np.exp(-((x[:, None] - 24) ** 2 + (x[None, :] - 24) ** 2) / 80.0)
    >>> f = np.array([disc * np.exp(0.6j * x[None, :]), 0.7 * disc + 0j])
    >>> obs = np.roll(np.abs(f[0] * np.exp(2.1j) + f[1]) ** 2, 2, axis=1)   # another phase, 2 px right
    >>> r, dy, dx = phase_free_mismatch(f, obs, shift=3)
    >>> (round(r, 6), dy, dx)
    (0.0, 0, 2)
    """
    obs = _check_obs(obs)
    shift = int(shift)
    if shift < 0:
        raise ValueError(f"shift must be an integer >= 0, got {shift!r}")
    fields = np.asarray(fields)
    single = fields.ndim == 3
    if fields.ndim not in (3, 4) or fields.shape[-2:] != obs.shape:
        raise ValueError(f"fields must have shape (K, {obs.shape[0]}, {obs.shape[1]}) or (B, K, "
                         f"{obs.shape[0]}, {obs.shape[1]}), got {fields.shape}")
    cols = glare_columns(fields.reshape((-1,) + fields.shape[-3:]))     # (B, J, M, N)
    nb, j = cols.shape[:2]
    fixed = np.zeros((0,) + obs.shape) if fixed is None else np.asarray(fixed, float).reshape((-1,) + obs.shape)
    if keep is not None:
        keep = np.asarray(keep, bool)
        if keep.shape != obs.shape:
            raise ValueError(f"keep must have the shape of obs {obs.shape}, got {keep.shape}")
        if not keep.all():
            best, dy, dx = _phase_free_on(cols, obs, fixed, shift, keep)
            return (float(best[0]), int(dy[0]), int(dx[0])) if single else (best, dy, dx)
    t = obs - obs.mean()
    total = float((t * t).sum())
    if total == 0:
        return (1.0, 0, 0) if single else (np.ones(nb), np.zeros(nb, int), np.zeros(nb, int))
    fixed = fixed - fixed.mean(axis=(1, 2), keepdims=True)
    m, n = obs.shape
    flat = cols.reshape(nb, j, -1)
    # a moved column is zero outside its support and taken as lying inside the window, so its sum
    # there does not move: the offset's share of the Gram matrix is one outer product of the means,
    # and the centred target and fixed images see it through plain correlations
    if shift:
        size = (sp_fft.next_fast_len(m + shift, real=True), sp_fft.next_fast_len(n + shift, real=True))
        spec = np.conj(sp_fft.rfft2(cols, size))
        rows = np.r_[0:shift + 1, size[0] - shift:size[0]]
        cs = np.r_[0:shift + 1, size[1] - shift:size[1]]

    def corr(img):
        # sum_r img(r) col(r - s) for every candidate, column and shift s: (B, J, S)
        if not shift:
            return (flat @ img.ravel())[..., None]
        c = sp_fft.irfft2(sp_fft.rfft2(img, size) * spec, size)
        return c[:, :, rows][:, :, :, cs].reshape(nb, j, -1)

    l, s = fixed.shape[0], (2 * shift + 1) ** 2
    mean = flat.mean(axis=2)
    gram = np.empty((nb, s, j + l, j + l))
    gram[:, :, :j, :j] = (flat @ flat.transpose(0, 2, 1) - flat.shape[2] * mean[:, :, None] * mean[:, None, :])[:, None]
    rhs = np.empty((nb, s, j + l))
    rhs[:, :, :j] = corr(t).transpose(0, 2, 1)
    if l:
        ff = fixed.reshape(l, -1)
        gram[:, :, j:, j:] = ff @ ff.T
        cross = np.stack([corr(img) for img in fixed], axis=-1)    # (B, J, S, L)
        gram[:, :, :j, j:] = cross.transpose(0, 2, 1, 3)
        gram[:, :, j:, :j] = cross.transpose(0, 2, 3, 1)
        rhs[:, :, j:] = ff @ t.ravel()
    best, dy, dx = _best_shift(gram, rhs, total, shift)
    if single:
        return float(best[0]), int(dy[0]), int(dx[0])
    return best, dy, dx


def _phase_free_on(cols, obs, fixed, shift, keep):
    """:func:`phase_free_mismatch` of the columns ``cols`` (B, J, M, N) on the pixels ``keep`` (M, N):
    (best residual (B,), dy (B,), dx (B,)).

    With pixels left out, a moved column's sums over the kept pixels change with the shift, so
    the Gram matrix is not one for all shifts: each entry is a correlation of the mask with a
    product of two columns (and the offset's of the mask with a column), by FFT as the
    right-hand side's. Only snippets with saturated pixels pay for it.
    """
    nb, j = cols.shape[:2]
    w = keep.astype(float)
    t = np.where(keep, obs - obs[keep].mean(), 0.0)
    total = float((t * t).sum())
    if total == 0:
        return np.ones(nb), np.zeros(nb, int), np.zeros(nb, int)
    # the offset is one more fixed image, so no column needs centring on the kept pixels
    fixed = np.concatenate([fixed, np.ones((1,) + obs.shape)])
    l = fixed.shape[0]
    m, n = obs.shape
    pairs = [(a, b) for a in range(j) for b in range(a, j)]
    prods = np.stack([cols[:, a] * cols[:, b] for a, b in pairs], axis=1)      # (B, P, M, N)
    s = (2 * shift + 1) ** 2
    spec_cols = spec_prods = None
    if shift:
        size = (sp_fft.next_fast_len(m + shift, real=True), sp_fft.next_fast_len(n + shift, real=True))
        rows = np.r_[0:shift + 1, size[0] - shift:size[0]]
        cs = np.r_[0:shift + 1, size[1] - shift:size[1]]
        # the stacks' spectra once: every image below is correlated with the same columns
        spec_cols, spec_prods = (np.conj(sp_fft.rfft2(a, size)) for a in (cols, prods))

    def corr(img, stack, spec):
        # sum_r img(r) stack(r - s) for every candidate, image of the stack and shift s: (B, K, S)
        if not shift:
            return np.einsum("bkmn,mn->bk", stack, img)[..., None]
        c = sp_fft.irfft2(sp_fft.rfft2(img, size) * spec, size)
        return c[:, :, rows][:, :, :, cs].reshape(stack.shape[0], stack.shape[1], -1)

    gram = np.empty((nb, s, j + l, j + l))
    pp = corr(w, prods, spec_prods)                                             # (B, P, S)
    for k, (a, b) in enumerate(pairs):
        gram[:, :, a, b] = gram[:, :, b, a] = pp[:, k]
    rhs = np.empty((nb, s, j + l))
    rhs[:, :, :j] = corr(t, cols, spec_cols).transpose(0, 2, 1)
    wf = fixed * w
    ff = wf.reshape(l, -1) @ fixed.reshape(l, -1).T
    gram[:, :, j:, j:] = ff
    for q in range(l):
        cross = corr(wf[q], cols, spec_cols).transpose(0, 2, 1)                 # (B, S, J)
        gram[:, :, :j, j + q] = cross
        gram[:, :, j + q, :j] = cross
    rhs[:, :, j:] = wf.reshape(l, -1) @ t.ravel()
    return _best_shift(gram, rhs, total, shift)


def _best_shift(gram, rhs, total, shift):
    """The least-squares fits of the normal equations ``gram`` (B, S, C, C), ``rhs`` (B, S, C) of
    each candidate and shift, and the best shift of each: (residual relative to ``total`` (B,),
    dy (B,), dx (B,))."""
    scale = np.sqrt(np.abs(np.diagonal(gram, axis1=2, axis2=3))).max(axis=1)     # (B, C)
    scale[scale == 0] = 1.0
    g = gram / (scale[:, None, :, None] * scale[:, None, None, :])
    r = rhs / scale[:, None, :]
    # a column that is all but zero (a glare point the window barely sees) must not blow up the fit
    g += 1e-10 * np.eye(g.shape[-1])
    coef = np.linalg.solve(g, r[..., None])[..., 0]
    res = np.clip((total - np.einsum("bsj,bsj->bs", r, coef)) / total, 0.0, 1.0)
    k = np.argmin(res, axis=1)
    offsets = np.r_[0:shift + 1, -shift:0]
    dy, dx = np.unravel_index(k, (2 * shift + 1, 2 * shift + 1))
    return res[np.arange(res.shape[0]), k], offsets[dy], offsets[dx]
