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

The SSIM and NCC functionals lie in [-1, 1] (lower is better) and take a batch of simulated snippets,
shape (K, M, N), so a global search or finite differences evaluate many candidates at once.
"""

import numpy as np
from scipy import ndimage

__all__ = ["ssim", "position_mismatch", "spectrum", "diameter_mismatch", "fit_gain_offset", "residual_mismatch"]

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
    s = sim.reshape(sim.shape[0], -1)
    o = obs.ravel()
    sm = s.mean(axis=1)
    om = o.mean()
    free = s - sm[:, None]
    var = (free * free).mean(axis=1)
    cov = (free * (o - om)[None]).mean(axis=1)
    a = np.where(var > 0, np.maximum(cov, 0) / np.where(var > 0, var, 1), 0.0)
    b = om - a * sm
    return a, b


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
    a, b = fit_gain_offset(sim, obs)
    free = obs - obs.mean()
    total = float((free * free).sum())
    if total == 0:
        out = np.ones(sim.shape[0])
    else:
        # r = obs - a sim - b, squared, in one buffer
        r = a[:, None, None] * sim
        np.subtract(obs[None], r, out=r)
        r -= b[:, None, None]
        r *= r
        out = r.sum(axis=(1, 2)) / total
    return float(out[0]) if single else out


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
