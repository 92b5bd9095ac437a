"""The inverse problem for one particle (paper section 4.2, extended), driven by nlopt.

Starting from a detection box:

1. initial guess: z from the box's PI diameter (``system.z_from_d_pi``), (x, y) from its centre
   (``system.from_pixels``); bounds from the box uncertainty (centre and diameter +- u pixels);
2. global diameter search over [d_min, d_max] on ``P_dia`` at the initial position (the Fourier
   magnitude does not care about the exact position): a uniform grid whose best local minima are
   refined by bounded 1-D searches (default), or nlopt's DIRECT-L (``global_search="direct"``);
   beside it, for the residual polish, the basins of the *phase-free* likelihood
   (``mismatch.phase_free_mismatch``: the least-squares residual with the glare points' relative
   phase fitted in closed form, over integer and half-pixel shifts within the box's uncertainty),
   each with the place that goes with it. Where noise swamps the spectrum or aliasing puts its
   best minimum on a wrong frequency, the likelihood still ranks the right basin (table 1: d
   outliers 7 -> 1 of 200 at +-1 px, 21 -> 5 at +-5 px);
3. stage 1: bounded local search of (x, y, z, d) on ``P_pos`` (no-interference image, eq. 27);
4. stage 2: bounded local search of (z, d) on ``P_pos + P_dia`` with (x, y) fixed (the paper's
   last step);
5. stage 3 (``polish=True``, beyond the paper): the image *with* interference on all four
   parameters. Its minimum is the exact parameters of a noise-free model image, where ``P_pos`` of
   the fringe-free image is biased along the z-d valley of constant fringe frequency; but it has
   local minima one fringe-phase period apart in d (0.36 um for the bubble preset), so a scan over d
   at that resolution picks the start. The default functional is the least-squares residual
   (``mismatch.residual_mismatch``): for white pixel noise its minimum is the maximum-likelihood
   estimate and its differences are likelihood ratios. From a box, y is first scanned over its
   interval on a half-speckle grid (``y_scan``): where PIs overlap, their cross-interference
   makes the residual's basin in y a speckle wide, narrower than stage 1 places it; then, for
   wide boxes, x at four fringe phases per x (``x_scan``), and the same scans in a frame's refits
   that screen the diameter basins again (``refit_scans``);
6. fringe branches: along the valley, neighbouring branches (d +- k periods, z shifted with it)
   fit almost equally well, and which one is right is decided only by the PI's size, i.e. by
   noise-limited information. Each neighbour is fitted locally, weighted by its likelihood
   relative to the best, and the result is the posterior mean over branches (``estimate="mean"``,
   the least mean-square-error estimate) or the best branch (``estimate="map"``);
7. uncertainty: the curvature (Fisher information) of the residual at the best fit, scaled by the
   residual's own noise level, plus the spread over branches; or, for the SSIM polish and without
   polish, the standard deviation of the final stage restarted from perturbed starts.

Every parameter is scaled to [0, 1] between its bounds before it reaches nlopt, so one step and
one tolerance fit all four. Snippets are rendered on the frame's own pixel grid (``window=``), so
a particle near the frame edge is fitted with what the frame shows of it.
"""

from dataclasses import dataclass, field
import numbers
import time

import numpy as np

from . import mismatch
from .box import Box
from ._parallel import one_blas_thread
from .render import render, render_each
from .scene import Emitters, Particles, illumination_phase

__all__ = ["fit_particle", "ParticleFit", "FitSettings", "LOCAL_ALGORITHMS"]

LOCAL_ALGORITHMS = ("bobyqa", "sbplx", "cobyla", "neldermead")


@dataclass(frozen=True)
class FitSettings:
    """Settings of :func:`fit_particle` (all keyword arguments of it).

    Parameters
    ----------
    d_range : (float, float)
        Diameter search interval (m), default 20-300 um.
    side : {1, -1}
        Side of focus of the particles (1: beyond the focal plane).
    global_search : {"grid", "direct"}
        Global diameter search: a uniform grid of ``grid_steps`` diameters with refinement of its
        ``grid_candidates`` best local minima, or DIRECT-L with ``direct_evals`` evaluations.
    grid_steps, grid_candidates, direct_evals : int
        Budgets of the global search.
    phase_free : bool
        Residual polish: add the basins of the phase-free likelihood
        (``mismatch.phase_free_mismatch``) to the global search's candidates. Table 1: d outliers
        7 -> 1 of 200 (+-1 px boxes), for about 0.4 s more per particle.
    wide_box_search : {"auto", True, False}
        Residual polish: searches for a start far from what the box says. (1) Also screen the
        basins of the residual sampled over the diameter grid with x following the PI's disc
        (``_valley_diameters``): ``P_dia`` at a box whose z is far off can be flat over the whole
        range for a small PI with few, aliased fringes. (2) Walk on along the fringe branches
        for as long as each is the best so far (up to ``_BRANCH_DESCENT`` more per side).
        (3) In a frame's refits from an estimate that screen the diameter basins again, start
        each other diameter with x moved to keep the estimate's disc in place, and add the
        residual's basins along that valley (``_valley_starts``): a droplet from a frame at
        +-5 px could sit in a basin 13-14 um small with x a pixel over, where the refits
        screened the true diameter at the wrong basin's x.
        ``"auto"``: where ``box_uncertainty_px >= WIDE_BOX_PX``, and in a frame's searches again
        from the box of a particle its model leaves unexplained (``fit_frame``'s restarts and
        boundary pass), whose first search from that box ended in a wrong basin. Table 2 at
        +-5 px: d outliers 33 -> 25 of 200 for 32 % more time per frame; at +-1 px it changed no
        outlier count (17) for 35 % more time, hence off there for the first search
        (bench/results/table2_low_noise*.md; on again in every search, 2026-12-21: 15 -> 16 for
        16 % more time, bench/results/latency_wide_box_bubbles_1px.md).
    local_algorithm : str
        nlopt local optimiser: one of ``LOCAL_ALGORITHMS``.
    xtol : float
        Relative tolerance on the scaled parameters.
    stage1_evals, stage2_evals : int
        Evaluation budgets of the two local stages.
    polish : bool
        Run stage 3 (interference image on all four parameters).
    polish_scan_um : float
        Half-width (um) of the fringe-branch scan in d before stage 3.
    polish_evals : int
        Evaluation budget of each stage-3 local search.
    polish_functional : {"residual", "ssim"}
        Stage-3 functional: least-squares residual (likelihood; default) or ``P_pos`` of the
        interference image plus ``P_dia``.
    polish_local : {"lm", "nlopt"}
        Local searches of the residual polish: Levenberg-Marquardt on the residual image
        (batched forward-difference Jacobians; default), or ``local_algorithm`` on the residual.
        Side by side (bench/results/table1.md, table1_bobyqa_polish.md, tradeoff.md) "nlopt" is
        1.26-1.32x slower with the same table-1 accuracy; on dense frames with +-5 px boxes it
        had fewer outliers (9 against 11 of 80, table2_low_noise_bobyqa_polish.md).
    lattice : bool
        Residual polish: start from the best point of a (z, d) lattice scan over the whole z
        interval (branches of the fringe phase), not only from stage 1's z.
    y_scan : bool
        Residual polish from a box: first scan y over its interval on a grid of half a speckle
        (:func:`_speckle_step`) and start every basin from the best y. Where PIs overlap, the
        cross-interference makes the residual's basin in y only a speckle wide (about 6 um for
        the presets), while the fringe-free ``P_pos`` and the phase-free residual barely see y
        there: without the scan, table-2 droplets from +-5 px boxes kept a y 2 px off and were
        sized tens of um small (docs/fitting.md).
    x_scan : {"auto", True, False}
        Then the same in x, at four fringe phases (quarter periods of d) per x: x moves the
        fringes with the disc, so the best x depends on the fringe phase. ``"auto"`` (default):
        for box uncertainties of at least ``WIDE_BOX_PX`` only; with +-1 px boxes it made as
        many table-2 outliers as it fixed, and worsened two clustered bubbles of the tests
        (docs/fitting.md).
    refit_scans : {"auto", True, False}
        The same scans (as ``y_scan`` and ``x_scan`` say) in the refits from an estimate that
        screen the diameter basins again (``refine_only`` with the re-screen: a frame's second
        sweep, its doubtful particles' re-screens, the boundary pass). An estimate of the first
        sweep, made with only the brighter neighbours in the model, can sit outside the
        speckle-wide basin in y as a box start can. ``"auto"`` (default): for box uncertainties
        of at least ``WIDE_BOX_PX`` only. Table 2 side by side (bench/results/latency_refit_scans_*.md):
        +-5 px d outliers 20 -> 16 of 200 for droplets at 60 deg and 10 -> 10 for bubbles, for
        4-11 % more time; with +-1 px boxes bubbles 15 -> 17 and droplets 10 -> 10, hence off there.
    branches : int
        Neighbouring fringe branches fitted on each side of the best one (residual polish). 0: none.
    branch_dchi2 : float
        The walk goes on past ``branches``, up to 3 more per side, while the outermost branch's
        chi-square is within this of the best branch's (0: only while it is the best). Branches
        that close carry likelihood weight (``exp(-dchi2 / 2)``) into the uncertainty of d and z:
        the default 4 raised the share of table-1 d errors within 2 sigma from 0.70 to 0.82 for
        12 % more time (bench/results/tradeoff.md).
    estimate : {"mean", "map"}
        Residual polish: report the likelihood-weighted mean over the fitted branches, or the best
        branch.
    ensemble : int
        Perturbed restarts of the final stage. For the SSIM polish and without polish their spread
        is the uncertainty; for the residual polish they are extra starts (the uncertainty comes
        from the likelihood).
    pad : int
        Zero padding of the diameter functional's FFT.
    observable : {"intensity", "modulus"}
        What the frame holds: a camera's intensity (default) or the field modulus of the paper.
    precision, backend, queue, terms
        Passed to :func:`ipicl.render`.
    seed : int
        Seed of the ensemble perturbations.
    box_reference : {"particle", "brightest"}
        What a box's centre marks: the particle centre's image (the chief ray through the
        aperture centre, ``system.to_pixels(x, y, z)``), or the centre of the brightest glare
        point's disc, which is what a detector finds on a double-disc PI (``ipicl.detect``). The
        two differ by ``w d / 2`` in x, up to ~15 px for a 300 um bubble.
    free_amplitude : bool
        In a frame, fit each particle's brightness relative to the modelled one (the scattering
        model's d and z dependence) instead of trusting it: for laser-sheet profiles,
        polarisation and absorption the model does not know. It costs the brightness as a clue
        to d and z. A lone particle's brightness is the frame gain either way.
    amplitude_range : (float, float)
        Bounds of that relative amplitude (field, not intensity), low <= 1 <= high.
    saturation : float or None
        The camera's saturation level (image units; e.g. 255 for an 8-bit frame, 4095 for a
        12-bit camera): a pixel at or above it says only that the intensity reached it. Where a
        snippet holds such pixels, every model image is first turned into what the camera
        records (``mismatch.Saturation``: gain and offset fitted on the pixels below the level,
        then clipped at it), and the closed-form couplings are fitted on those pixels only.
        None (default): no pixel is taken as clipped. A snippet without saturated pixels is
        fitted exactly as without the setting.
    """

    d_range: tuple = (20e-6, 300e-6)
    side: int = 1
    global_search: str = "grid"
    grid_steps: int = 60
    grid_candidates: int = 2
    direct_evals: int = 100
    phase_free: bool = True
    wide_box_search: object = "auto"
    local_algorithm: str = "bobyqa"
    xtol: float = 1e-4
    stage1_evals: int = 80
    stage2_evals: int = 60
    polish: bool = True
    polish_scan_um: float = 1.5
    polish_evals: int = 80
    polish_functional: str = "residual"
    polish_local: str = "lm"
    lattice: bool = True
    y_scan: bool = True
    x_scan: object = "auto"
    refit_scans: object = "auto"
    branches: int = 1
    branch_dchi2: float = 4.0
    estimate: str = "map"
    ensemble: int = 0
    pad: int = 2
    observable: str = "intensity"
    precision: str = "double"
    backend: object = "numpy"
    queue: object = None
    terms: int = 10
    seed: int = 0
    box_reference: str = "particle"
    free_amplitude: bool = False
    amplitude_range: tuple = (1e-2, 1e2)
    saturation: object = None

    def __post_init__(self):
        if not _real_pair(self.d_range) or not 0 < self.d_range[0] < self.d_range[1]:
            raise ValueError(f"d_range must be (d_min, d_max) with 0 < d_min < d_max (m), got {self.d_range!r}")
        for name in ("phase_free", "polish", "lattice", "free_amplitude"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        for name, low in (("grid_steps", 1), ("grid_candidates", 1), ("direct_evals", 1), ("stage1_evals", 1),
                          ("stage2_evals", 1), ("polish_evals", 1), ("ensemble", 0), ("pad", 1), ("seed", 0)):
            if not _integer(getattr(self, name), low):
                raise ValueError(f"{name} must be an integer >= {low}, got {getattr(self, name)!r}")
        if self.terms not in (10, 15) or isinstance(self.terms, (bool, np.bool_)):
            raise ValueError(f"terms must be 10 or 15 (aperture expansion), got {self.terms!r}")
        if self.precision not in ("single", "double"):
            raise ValueError(f"precision must be 'single' or 'double', got {self.precision!r}")
        if not (self.backend is None or isinstance(self.backend, str) and self.backend in ("numpy", "opencl")):
            raise ValueError(f"backend must be 'numpy', 'opencl' or None, got {self.backend!r}")
        if not (_real(self.xtol) and 0 < self.xtol < 1):
            raise ValueError(f"xtol must be in (0, 1) (relative step of the local searches), got {self.xtol!r}")
        if self.local_algorithm not in LOCAL_ALGORITHMS:
            raise ValueError(f"local_algorithm must be one of {LOCAL_ALGORITHMS}, got {self.local_algorithm!r}")
        if self.observable not in ("intensity", "modulus"):
            raise ValueError(f"observable must be 'intensity' or 'modulus', got {self.observable!r}")
        lo, hi = self.amplitude_range if _real_pair(self.amplitude_range) else (np.nan, np.nan)
        if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo <= 1 <= hi):
            raise ValueError(f"amplitude_range must be (low, high) with 0 < low <= 1 <= high, got {self.amplitude_range!r}")
        if self.box_reference not in ("particle", "brightest"):
            raise ValueError(f"box_reference must be 'particle' or 'brightest', got {self.box_reference!r}")
        if self.polish_functional not in ("residual", "ssim"):
            raise ValueError(f"polish_functional must be 'residual' or 'ssim', got {self.polish_functional!r}")
        if self.polish_local not in ("nlopt", "lm"):
            raise ValueError(f"polish_local must be 'nlopt' or 'lm', got {self.polish_local!r}")
        if self.estimate not in ("mean", "map"):
            raise ValueError(f"estimate must be 'mean' or 'map', got {self.estimate!r}")
        if not (_real(self.branch_dchi2) and 0 <= self.branch_dchi2 <= 100):
            raise ValueError(f"branch_dchi2 must be in [0, 100] (chi-square), got {self.branch_dchi2!r}")
        if not (_integer(self.branches, 0) and self.branches <= 20):
            raise ValueError(f"branches must be an integer in [0, 20], got {self.branches!r}")
        if self.global_search not in ("grid", "direct"):
            raise ValueError(f"global_search must be 'grid' or 'direct', got {self.global_search!r}")
        if self.side not in (1, -1) or isinstance(self.side, (bool, np.bool_)):
            raise ValueError(f"side must be 1 (beyond focus, z > 0) or -1 (in front, z < 0), got {self.side!r}")
        if not isinstance(self.y_scan, (bool, np.bool_)):
            raise ValueError(f"y_scan must be True or False, got {self.y_scan!r}")
        for name in ("wide_box_search", "x_scan", "refit_scans"):
            if not (isinstance(getattr(self, name), bool) or getattr(self, name) == "auto"):
                raise ValueError(f"{name} must be 'auto', True or False, got {getattr(self, name)!r}")
        if not (self.saturation is None or _real(self.saturation)):
            raise ValueError(f"saturation must be None or a finite number (image units: the level at which the "
                             f"camera clips), got {self.saturation!r}")
        if not (_real(self.polish_scan_um) and 0 <= self.polish_scan_um <= 50):
            raise ValueError(f"polish_scan_um must be in [0, 50] um, got {self.polish_scan_um!r}")


def _real(value):
    """Whether ``value`` is a finite real number (not a bool, not a string)."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_)) and bool(np.isfinite(value))


def _integer(value, low):
    """Whether ``value`` is a whole real number (not a bool, not a string) >= ``low``."""
    return _real(value) and value == int(value) and value >= low


def _real_pair(value):
    """Whether ``value`` is a pair of finite real numbers."""
    try:
        lo, hi = value
    except (TypeError, ValueError):
        return False
    return _real(lo) and _real(hi)


@dataclass
class ParticleFit:
    """Result of :func:`fit_particle`.

    Attributes
    ----------
    x, y, z, d : float
        Fitted centre (m) and diameter (m).
    status : str
        ``"ok"``; ``"at_bound"`` (a parameter ended on its bound: the box uncertainty, or for d
        ``d_range``, may be too small); ``"low_signal"`` (the particle explains the snippet at less than
        :data:`LOW_SIGNIFICANCE` noise sigma: the frame barely shows it, its parameters are not
        to be trusted); ``"no_fringes"`` (one glare point at the particle's scattering angle and
        diameter, e.g. droplets in air between about 83 and 138 deg: no fringes, d is not
        measured, see ``uncertainty``); ``"poor_fit"`` (SSIM below 0.05: wrong model or not a
        particle); ``"failed"`` (the optimiser or the model failed; parameters are the initial
        guess).
    uncertainty : dict
        Standard deviation of x, y, z, d (m): from the likelihood (residual polish: curvature at
        the best fit plus the spread over fringe branches), else over perturbed restarts (nan
        when ``ensemble=0``).
    mismatch : dict
        Final ``position`` (P_pos, no interference), ``diameter`` (P_dia), ``coherent`` (P_pos of
        the image with interference), ``total`` (P_pos + P_dia), ``residual`` (1 - R^2 of the
        image with interference), ``significance`` (noise sigma by which the particle stands out
        of its snippet, :func:`significance`) and ``structure`` (the residual's neighbour
        correlation in standard errors of white noise, ``mismatch.residual_structure``: about 1
        where the model explains the snippet to its pixel noise; above about 5 the residual holds
        what the model does not explain, e.g. a background gradient, saturation, a wrong optical
        system or an unmodelled neighbour, and the uncertainties, which are statistical, do not
        cover that error; also large for noise-free images).
    evaluations : int
        Forward-model evaluations.
    seconds : float
        Wall time.
    initial : dict
        Initial guess from the box, and the global search's diameter.
    message : str
        Why the status is not "ok".
    on_bound : tuple of str
        The parameters (of "x", "y", "z", "d") that ended on a bound of their search interval,
        whatever the status.
    """

    x: float
    y: float
    z: float
    d: float
    status: str
    uncertainty: dict
    mismatch: dict
    evaluations: int
    seconds: float
    initial: dict = field(default_factory=dict)
    message: str = ""
    on_bound: tuple = ()

    @property
    def particles(self):
        """The fit as a one-particle :class:`~ipicl.scene.Particles`."""
        return Particles(self.x, self.y, self.z, self.d)


def _check_image(image):
    img = np.asarray(image)
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"image must be a non-empty 2-D array, got shape {img.shape}")
    if img.dtype.kind not in "biuf":
        raise ValueError(f"image must be real numbers, got dtype {img.dtype}")
    img = img.astype(np.float64)
    if not np.all(np.isfinite(img)):
        raise ValueError("image must be finite (no NaN or inf pixels): mask bad pixels before fitting")
    return img


def snippet_window(shape, box, u):
    """Window (row0, col0, rows, cols) of the frame that holds a PI of this box, clipped to the frame."""
    rows, cols = shape
    half = int(np.ceil(0.5 * (box.d_px + u) * 1.15 + u + 3))
    r0 = max(0, int(np.floor(box.y_px)) - half)
    c0 = max(0, int(np.floor(box.x_px)) - half)
    r1 = min(rows, int(np.floor(box.y_px)) + half + 1)
    c1 = min(cols, int(np.floor(box.x_px)) + half + 1)
    return (r0, c0, max(r1 - r0, 0), max(c1 - c0, 0))


#: relative margin of :func:`_d_px_limits` inside the diameters ``z_from_d_pi`` refuses
_D_PX_MARGIN = 1e-6


def _d_px_limits(system, side=1):
    """PI diameters (pixels) that depths on one side of focus give: the open interval a box's
    ``d_px`` must lie in.

    ``OpticalSystem.d_pi_range``, both ends pulled in by a relative ``1e-6`` so that every
    diameter inside maps to a depth.

    Parameters
    ----------
    system : OpticalSystem
    side : {1, -1}
        1: beyond the focal plane (z > 0); -1: in front of it (z < 0).

    Returns
    -------
    (float, float)
        Lowest and highest PI diameter (pixels), exclusive.

    Examples
    --------
    >>> from ipicl import presets
    >>> [round(v) for v in _d_px_limits(presets.bubble_tank())]
    [0, 4140]
    """
    low, high = system.d_pi_range(side)
    return low * (1 + _D_PX_MARGIN) / system.pixel_pitch, high * (1 - _D_PX_MARGIN) / system.pixel_pitch


def piston_phase(system, x, z):
    """Phase (rad, in [0, 2 pi)) common to all glare points of a particle at (x, z), float64.

    ``k n z`` (the renderer's path from the particle to the focal plane) plus the illuminating
    wave's phase at the particle (``scene.illumination_phase``).
    Dividing a particle's field by ``exp(i piston)`` leaves a field that varies on the scale of
    the PI's size and fringes, not of the wavelength.

    Parameters
    ----------
    system : OpticalSystem
    x : float or ndarray of shape (N,)
        Particle centre along the scattering-plane direction (m).
    z : float or ndarray of shape (N,)
        Distance from the focal plane (m).

    Returns
    -------
    float or ndarray of shape (N,)
        Phase in [0, 2 pi) (rad).

    Examples
    --------
    >>> from ipicl import presets
    >>> s = presets.bubble_tank()
    >>> a, b = piston_phase(s, 0.0, 4e-3), piston_phase(s, 0.0, 4e-3 + 0.1e-6)
    >>> round(float((b - a) % (2 * np.pi)), 2)   # 0.1 um of z: 2 pi / 0.345 um at 99 deg in water
    1.82
    """
    k_n = 2 * np.pi / system.wavelength * system.n_medium
    return np.mod(np.mod(k_n * z, 2 * np.pi) + illumination_phase(system, x, z), 2 * np.pi)


# bytes of complex fields that one batched render (``ipicl.render_each``) of a grid or scan may
# hold: tens of candidates of a 100 x 100 px snippet, a few of the largest
_BATCH_BYTES = 16 << 20


class _Problem:
    """Snippet, bounds and objective functions of one particle."""

    def __init__(self, image, system, box, u, st, background=None, window=None):
        self.system = system
        self.background = background
        self.st = st
        self.u = u
        self.shape = image.shape
        rows, cols = image.shape
        if not (-0.5 <= box.x_px <= cols - 0.5 and -0.5 <= box.y_px <= rows - 0.5):
            raise ValueError(f"box centre ({box.x_px!r}, {box.y_px!r}) lies outside the image of shape {image.shape}: "
                             f"box x_px must be in [-0.5, {cols - 0.5}] and y_px in [-0.5, {rows - 0.5}] pixels")
        pitch = system.pixel_pitch
        lo_px, hi_px = _d_px_limits(system, st.side)
        if not lo_px < box.d_px < hi_px:
            where = "beyond focus (side=1)" if st.side == 1 else "in front of focus (side=-1)"
            raise ValueError(f"box d_px must be in ({lo_px:.6g}, {hi_px:.6g}) pixels, the PI diameters of depths "
                             f"{where} in this system, got {box.d_px!r}")
        # the part of the box's trust interval that a depth on this side of focus gives
        d_lo_px, d_hi_px = np.clip([max(box.d_px - u, 1.0), box.d_px + u], lo_px, hi_px)
        self.z0 = system.z_from_d_pi(box.d_px * pitch, side=st.side)
        zb = sorted(system.z_from_d_pi(np.array([d_lo_px, d_hi_px]) * pitch, side=st.side))
        x0, y0 = system.from_pixels(box.x_px, box.y_px, self.z0, image.shape)
        xa, ya = system.from_pixels(box.x_px - u, box.y_px - u, self.z0, image.shape)
        xb, yb = system.from_pixels(box.x_px + u, box.y_px + u, self.z0, image.shape)
        self.x0, self.y0 = float(x0), float(y0)
        self.lower = np.array([min(xa, xb), min(ya, yb), zb[0], st.d_range[0]], dtype=np.float64)
        self.upper = np.array([max(xa, xb), max(ya, yb), zb[1], st.d_range[1]], dtype=np.float64)
        # what the box marks in x, before _recentre moves it to the particle centre
        self.x_box = self.x0
        self.x_box_bounds = (float(self.lower[0]), float(self.upper[0]))
        if window is None:
            window = snippet_window(image.shape, box, u)
        r0, c0, nr, nc = window
        r1, c1 = r0 + nr, c0 + nc
        if nr < 7 or nc < 7:
            raise ValueError("the box leaves fewer than 7 x 7 pixels of the image to fit")
        self.window = (r0, c0, nr, nc)
        self.obs = image[r0:r1, c0:c1]
        if self.obs.max() == self.obs.min():
            raise ValueError("the image is constant inside the box: nothing to fit")
        self.obs_spec = mismatch.spectrum(self.obs, st.pad)
        self.snip = mismatch.ObservedSnippet(self.obs)
        self.camera = mismatch.Saturation.of(self.obs, st.saturation)
        target = self.obs ** 2 if st.observable == "modulus" else self.obs
        # centred targets of the closed-form fits (coupling, shares): intensity-like and modulus-like images
        self._power_target = (target - target.mean()).ravel()
        self._modulus_target = (self.obs - self.obs.mean()).ravel()
        self.evals = 0

    def _render(self, p, mode, beta=None):
        """Snippet of the frame model with this particle at p and the background (other particles).

        With a background, ``"intensity"`` is ``|beta f + B|^2``, ``f`` the particle's field
        without its piston phase and ``beta = A exp(i psi)`` the given complex coupling or else
        the one that fits the observed snippet best (:meth:`coupling`); ``A`` is 1 (the modelled
        brightness) unless ``free_amplitude``, which also fits the particle's share of the
        fringe-free and own-fringe images.
        """
        self.evals += 1
        raw = render(self.system, Particles._built(p), self.shape, mode=self._raw_mode(mode), **self._render_kw())
        return self._finish(p, mode, raw, beta)

    def _render_kw(self):
        st = self.st
        return dict(window=self.window, precision=st.precision, backend=st.backend, queue=st.queue,
                    terms=st.terms)

    def _render_many(self, ps, mode):
        """``[self._render(p, mode) for p in ps]`` (``ps`` of shape (B, 4)) as an array
        (B, M, N), the particles rendered in one :func:`ipicl.render_each` call."""
        self.evals += len(ps)
        raw = render_each(self.system, Particles._built(ps), self.shape, mode=self._raw_mode(mode),
                          **self._render_kw())
        return np.array([self._finish(p, mode, r) for p, r in zip(ps, raw)])

    def _each(self, ps, mode, functional):
        """``functional`` (batch -> (B,)) of the images of ``ps`` (B, 4), rendered a chunk at a
        time: tens of candidates of a 100 x 100 px snippet per call amortise the overhead and
        bound the memory."""
        ps = np.asarray(ps, dtype=np.float64).reshape(-1, 4)
        chunk = max(1, _BATCH_BYTES // (16 * self.obs.size))
        return np.concatenate([np.atleast_1d(functional(self._render_many(ps[a:a + chunk], mode)))
                               for a in range(0, len(ps), chunk)])

    def _raw_mode(self, mode):
        if mode == "own":
            return "intensity"
        if mode == "intensity" and self.background is not None:
            return "field"
        return mode

    def _finish(self, p, mode, img, beta=None):
        """:meth:`_render`'s image from the particle's own render ``img`` (of ``_raw_mode(mode)``):
        the frame model, as the camera records it where the snippet holds saturated pixels."""
        img = self._model(p, mode, img, beta)
        return img if self.camera is None else self.camera(img)

    def _model(self, p, mode, img, beta=None):
        """The frame model of :meth:`_finish`, before the camera's clipping."""
        x, y, z, d = p
        bg = self.background
        free = bg is not None and self.st.free_amplitude
        if mode == "own":
            # each particle's own fringes, no cross-interference between particles (see p_dia)
            if bg is not None:
                img = (self._share(img, bg.own, self._power_target, 2) if free else 1.0) * img + bg.own
            return np.sqrt(img) if self.st.observable == "modulus" else img
        if mode == "intensity" and bg is not None:
            # the piston only turns the coupling: it is applied to that scalar, not to the field
            turn = np.exp(-1j * piston_phase(self.system, x, z))
            if beta is None:
                gamma, img = self._fit_coupling(img)
                beta = gamma / turn
            else:
                g = (beta * turn) * img
                g += bg.field
                img = g.real * g.real
                img += g.imag * g.imag
            self.last_coupling = beta
        elif bg is not None:
            if free:
                power = 2 if mode == "incoherent_intensity" else 1
                img = self._share(img, bg.incoherent, self._power_target if power == 2 else self._modulus_target,
                                  power) * img
            img = img + bg.incoherent
        if self.st.observable == "modulus" and mode == "intensity":
            return np.sqrt(img)
        return img

    def _lstsq(self, cols, target):
        """Least-squares coefficients of ``cols`` (K, P), centred here, for the centred ``target`` (P,),
        on the snippet's unsaturated pixels: a clipped pixel does not follow a linear model."""
        if self.camera is not None:
            cols, target = cols[:, self.camera.keep], target[self.camera.keep]
        cols = cols - cols.mean(axis=1, keepdims=True)
        k = cols.shape[0]
        gram = np.empty((k, k))
        # row by row: a (K, P) @ (P, K) product of a few rows costs twice the K (K + 1) / 2 dot products
        for i in range(k):
            for j in range(i, k):
                gram[i, j] = gram[j, i] = np.dot(cols[i], cols[j])
        scale = np.sqrt(np.diag(gram))
        scale[scale == 0] = 1.0
        rhs = cols @ target / scale
        gram /= np.outer(scale, scale)
        # unit diagonal: a determinant above 1e-8 bounds the smallest eigenvalue above
        # 1e-8 / K^(K-1), far above what rcond=1e-12 would cut, and a direct solve costs a tenth
        # of the SVD (once per evaluation of the fit)
        if np.linalg.det(gram) > 1e-8:
            return np.linalg.solve(gram, rhs) / scale
        return np.linalg.lstsq(gram, rhs, rcond=1e-12)[0] / scale

    def _share(self, own, background, target, power):
        """Scale of the particle's image against the background's that fits the snippet best.

        The scale is the amplitude to ``power`` (2 for intensities, 1 for moduli), bounded by
        ``amplitude_range``; 1 where the background does not constrain it.
        """
        lo, hi = self.st.amplitude_range
        c = self._lstsq(np.stack([own.ravel(), background.ravel()]), target)
        if not c[1] > 0:
            return 1.0
        return float(np.clip(c[0] / c[1], lo ** power, hi ** power))

    def _fit_coupling(self, f):
        """Complex factor (amplitude and phase psi) of the field ``f`` (M, N) that fits the snippet
        best, and the snippet's model image ``|A exp(i psi) f + B|^2`` (M, N) with it.

        ``|A exp(i psi) f + B|^2 = A^2 |f|^2 + |B|^2 + A cos(psi) 2 Re(f B*) - A sin(psi) 2 Im(f B*)``
        is linear in (A^2, A cos psi, A sin psi) with the gain and offset: least squares, then
        psi = atan2 and, for ``free_amplitude``, A^2 from the ratio of the first two coefficients
        (A = 1 otherwise). The image is that sum of the columns, not a second pass over ``f``.
        """
        bg = self.background
        free = self.st.free_amplitude
        # the columns are written in place into one (K, P) array: no stack of temporaries
        cols = np.empty((4 if free else 3, f.size))
        own, re, im = (cols[i].reshape(f.shape) for i in (0, -2, -1))
        np.multiply(f.real, f.real, out=own)
        own += f.imag * f.imag
        cross = f * np.conj(bg.field)
        np.multiply(cross.real, 2, out=re)
        np.multiply(cross.imag, -2, out=im)
        if not free:
            own += bg.power
            _, c, s = self._lstsq(cols, self._power_target)
            psi = float(np.arctan2(s, c)) if (c or s) else 0.0
            return np.exp(1j * psi), self._columns_image(1.0, psi, own, re, im)
        cols[1] = bg.power.ravel()
        a2, a0, c, s = self._lstsq(cols, self._power_target)
        psi = float(np.arctan2(s, c)) if (c or s) else 0.0
        amp = 1.0
        if a0 > 0:
            lo, hi = self.st.amplitude_range
            amp2 = a2 / a0 if a2 > 0 else (c * c + s * s) / a0 ** 2
            amp = float(np.sqrt(np.clip(amp2, lo ** 2, hi ** 2)))
        img = own * (amp * amp)
        img += bg.power
        return amp * np.exp(1j * psi), self._columns_image(amp, psi, img, re, im)

    @staticmethod
    def _columns_image(amp, psi, base, re, im):
        """``base + amp (cos(psi) re + sin(psi) im)`` (M, N), written into ``base``."""
        base += re * (amp * np.cos(psi))
        base += im * (amp * np.sin(psi))
        return base

    def coupling(self, p):
        """Complex factor ``A exp(i psi)`` of the particle's piston-free field against the background's, at p.

        The phase between two particles' fields is ``k n`` times the difference of their optical
        paths, which changes by 2 pi per 0.4 um of z or x: far below what the PI's size and
        position resolve. So it is not taken from (x, z) but fitted, in closed form, as a
        nuisance parameter (:meth:`_fit_coupling`), with the amplitude where it is free.
        1 without a background.
        """
        if self.background is None:
            return 1.0 + 0j
        self._render(p, "intensity")
        return complex(self.last_coupling)

    def p_pos(self, p):
        mode = "incoherent_intensity" if self.st.observable == "intensity" else "incoherent_modulus"
        return mismatch.position_mismatch(self._render(p, mode), self.obs)

    def p_dia(self, p):
        """``P_dia`` of the particle with the others' own fringes but not their cross-interference.

        The cross terms between overlapping particles oscillate with the particles' separation,
        far faster than their own fringes and wrongly placed until every position is right; in
        the model they bias the diameter search by microns (measured on a noise-free overlap
        with the others' true fields), left out they act as noise.
        """
        return mismatch.diameter_mismatch(self._render(p, "own"), self.obs, self.st.pad, self.obs_spec)

    def p_residual(self, p):
        """Least-squares residual of the image with interference (``mismatch.residual_mismatch``)."""
        return float(self._residual(self._render(p, "intensity")[None])[0])

    @staticmethod
    def _finite(values):
        """``values`` computed from rendered images, which a non-finite pixel makes non-finite."""
        if not np.all(np.isfinite(values)):
            raise ValueError("the rendered image is not finite (NaN or inf pixels)")
        return values

    def _residual(self, imgs):
        """``mismatch.residual_mismatch`` of rendered images (K, M, N) against the snippet: (K,)."""
        return self._finite(mismatch._residual(imgs, self.snip))

    def _rows(self, imgs):
        """Residual images of rendered images (K, M, N) as rows (K, M N), scaled so that a row's
        sum of squares is its ``residual_mismatch``."""
        return self._finite(mismatch._residual_rows(imgs, self.snip)) * (1.0 / np.sqrt(self.snip.total))

    def residual_rows(self, ps):
        """Residual images ``obs - (a sim + b)`` of ``ps`` (B, 4), each as a row (B, M N), scaled
        so that a row's sum of squares is :meth:`p_residual`."""
        return self._each(ps, "intensity", self._rows)

    def p_residual_many(self, ps):
        """:meth:`p_residual` of each of ``ps`` (B, 4): ndarray (B,)."""
        return self._each(ps, "intensity", self._residual)

    def p_dia_many(self, ps):
        """:meth:`p_dia` of each of ``ps`` (B, 4): ndarray (B,)."""
        return self._each(ps, "own", lambda imgs: mismatch.diameter_mismatch(imgs, self.obs, self.st.pad,
                                                                             self.obs_spec))

    def p_residual_others(self):
        """``residual_mismatch`` of the model without this particle: the others only (1 without them)."""
        if self.background is None:
            return 1.0
        img = self.background.power
        img = np.sqrt(img) if self.st.observable == "modulus" else img
        if self.camera is not None:
            img = self.camera(img)
        return mismatch.residual_mismatch(img, self.obs)

    def p_coherent(self, p):
        """P_pos of the image with interference plus P_dia, from one render."""
        img = self._render(p, "intensity")
        return (mismatch.position_mismatch(img, self.obs)
                + mismatch.diameter_mismatch(img, self.obs, self.st.pad, self.obs_spec))


def _nlopt_algorithm(name, dim):
    import nlopt

    return {"bobyqa": nlopt.LN_BOBYQA, "sbplx": nlopt.LN_SBPLX, "cobyla": nlopt.LN_COBYLA,
            "neldermead": nlopt.LN_NELDERMEAD}[name]


def _minimise(fun, x0, lower, upper, algorithm, maxeval, xtol, global_search=False):
    """Bounded minimisation on parameters scaled to [0, 1]; returns (x, f)."""
    import nlopt

    lower = np.asarray(lower, float)
    upper = np.asarray(upper, float)
    span = upper - lower
    dim = lower.size
    best = {"f": np.inf, "x": np.clip(np.asarray(x0, float), lower, upper)}

    def wrapped(s, grad):
        x = lower + span * np.clip(s, 0, 1)
        f = float(fun(x))
        if not np.isfinite(f):
            f = 1e3
        if f < best["f"]:
            best.update(f=f, x=x)
        return f

    opt = nlopt.opt(nlopt.GN_DIRECT_L if global_search else _nlopt_algorithm(algorithm, dim), dim)
    opt.set_lower_bounds(np.zeros(dim))
    opt.set_upper_bounds(np.ones(dim))
    opt.set_min_objective(wrapped)
    opt.set_maxeval(int(maxeval))
    if not global_search:
        opt.set_xtol_rel(xtol)
        opt.set_initial_step(np.full(dim, 0.1))
    s0 = np.clip((best["x"] - lower) / span, 0, 1)
    if not global_search and np.any((s0 < 0.1) | (s0 > 0.9)):
        # BOBYQA moves a start within one initial step of a bound before its first evaluation:
        # evaluate the start itself, so the result is never worse than it
        wrapped(s0, None)
    try:
        opt.optimize(s0)
    except (nlopt.RoundoffLimited, nlopt.ForcedStop):
        pass
    return best["x"], best["f"]


def _levenberg_marquardt(prob, p0, lower, upper, maxeval, xtol):
    """Bounded Levenberg-Marquardt on the residual image of ``prob``: (p, f), f = ``p_residual``.

    The residual is a sum of squares over the snippet's pixels, so Gauss-Newton steps converge in
    a few iterations from a start in the minimum's basin; each iteration's forward-difference
    Jacobian is one batched render of 4 candidates (:meth:`_Problem.residual_rows`), which costs
    about two single renders. Parameters are scaled to [0, 1] on the bounds; a parameter on a
    bound whose gradient points outward is held there (projected steps).
    """
    lower = np.asarray(lower, float)
    upper = np.asarray(upper, float)
    span = np.where(upper > lower, upper - lower, 1.0)

    def rows(s):
        return prob.residual_rows(lower + span * np.atleast_2d(s))

    s = np.clip((np.asarray(p0, float) - lower) / span, 0, 1)
    r = rows(s)[0]
    f = float(r @ r)
    used = 1
    lam = 1e-3
    while used + 5 <= maxeval:
        h = np.where(s + _LM_STEP <= 1, _LM_STEP, -_LM_STEP)
        jac = ((rows(s + np.diag(h)) - r) / h[:, None]).T
        used += 4
        a = jac.T @ jac
        g = jac.T @ r
        free = ~(((s <= 0) & (g > 0)) | ((s >= 1) & (g < 0)))
        if not free.any():
            break
        af, gf = a[np.ix_(free, free)], g[free]
        damp = np.diag(np.diag(af)) + 1e-12 * max(float(np.trace(af)), 1e-300) * np.eye(gf.size)
        moved = gain = 0.0
        while used < maxeval and lam < 1e8:
            step = np.zeros_like(s)
            try:
                step[free] = np.linalg.solve(af + lam * damp, -gf)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            trial = np.clip(s + step, 0, 1)
            r_t = rows(trial)[0]
            used += 1
            f_t = float(r_t @ r_t)
            if f_t < f:
                moved = float(np.max(np.abs(trial - s)))
                gain = (f - f_t) / max(f, 1e-300)
                s, r, f = trial, r_t, f_t
                lam = max(lam / 10, 1e-9)
                break
            lam *= 10
        # no accepted step, a step below the tolerance, or no relative gain left: converged
        if moved < xtol or gain < 1e-10:
            break
    return lower + span * s, f


#: Box uncertainty (pixels) from which the ``"auto"`` settings (``wide_box_search``,
#: ``x_scan``, ``refit_scans``) are on.
WIDE_BOX_PX = 2.0


def _wide_box(prob, setting):
    """Whether an ``"auto"``/True/False setting for wide boxes (``FitSettings.wide_box_search``,
    ``FitSettings.x_scan``, ``FitSettings.refit_scans``) is on for this problem's box uncertainty."""
    if setting == "auto":
        return prob.u >= WIDE_BOX_PX
    return bool(setting)


#: Most branches the residual polish walks on past ``branches + 3`` per side while each is the
#: best so far (60 bubble-preset periods: 21 um of d).
_BRANCH_DESCENT = 60

#: Least fringe contrast (product of the two glare points' magnitudes), relative to the
#: strongest pair's, of a glare-point pair whose period :func:`_fringe_period` counts.
_PAIR_CONTRAST = 0.05

#: Forward-difference step of :func:`_levenberg_marquardt`, in units of each parameter's interval.
_LM_STEP = 1e-4


def _grid_minima(vals, k):
    """Indices of the ``k`` lowest local minima of a 1-D grid of values (ends included), lowest first."""
    interior = np.r_[True, vals[1:] < vals[:-1]] & np.r_[vals[:-1] <= vals[1:], True]
    minima = np.nonzero(interior)[0]
    return minima[np.argsort(vals[minima])][:k]


def _global_diameter(prob, st, base=None):
    """Diameters of the best minima of ``P_dia`` at a fixed position, best first.

    The grid search returns its ``grid_candidates`` refined minima (distinct basins: an aliased
    or overlapped PI can put the true one second), DIRECT-L its single best point.
    """
    lo, hi = st.d_range
    base = np.array([prob.x0, prob.y0, prob.z0]) if base is None else np.asarray(base, float)

    def f(d):
        return prob.p_dia(np.r_[base, d])

    if st.global_search == "direct":
        d, _ = _minimise(lambda v: f(v[0]), [0.5 * (lo + hi)], [lo], [hi], None, st.direct_evals, None,
                         global_search=True)
        return [float(d[0])]
    ds = np.linspace(lo, hi, st.grid_steps)
    vals = prob.p_dia_many(np.column_stack([np.broadcast_to(base, (ds.size, 3)), ds]))
    minima = _grid_minima(vals, st.grid_candidates)
    step = ds[1] - ds[0] if ds.size > 1 else hi - lo
    found = []
    for i in minima:
        a, b = max(lo, ds[i] - step), min(hi, ds[i] + step)
        d, fd = _minimise(lambda v: f(v[0]), [ds[i]], [a], [b], "bobyqa", 20, 1e-5)
        found.append((min(fd, vals[i]), float(d[0]) if fd <= vals[i] else float(ds[i])))
    return [d for _, d in sorted(found)]


def _glare_fields(prob, p, dx=(0.0,)):
    """Field (K, M, N) of each of the K glare points of the particle at p on the snippet, for the
    particle moved by each of ``dx`` (m) in x: a list, one array per move.

    Their common phase is whatever the renderer gives: only ``|f_k|^2`` and ``f_k f_l*`` are used.
    """
    return _glare_fields_many(prob, [p], [dx])[0]


def _glare_fields_many(prob, ps, moves):
    """:func:`_glare_fields` of each particle ``ps[i]`` with its own moves ``moves[i]``: a list
    of lists, every glare point of every move rendered in one :func:`ipicl.render_each` call."""
    ps = np.asarray(ps, dtype=np.float64).reshape(-1, 4)
    em = Particles(*ps.T).emitters(prob.system)
    xs, ys, zs, amps, owner = [], [], [], [], []
    for i, dx in enumerate(moves):
        k = em.group == i
        for j, move in enumerate(dx):
            prob.evals += 1
            xs.append(em.x[k] + move)
            ys.append(em.y[k])
            zs.append(em.z[k])
            amps.append(em.amplitude[k])
            owner.append((i, j, int(k.sum())))
    x, y, z, amp = (np.concatenate(v) for v in (xs, ys, zs, amps))
    fields = render_each(prob.system, Emitters._built(x, y, z, amp, np.arange(x.size)), prob.shape,
                         mode="field", **prob._render_kw())
    out = [[None] * len(dx) for dx in moves]
    start = 0
    for i, j, n in owner:
        out[i][j] = fields[start:start + n]
        start += n
    return out


def _phase_free_candidates(prob, st, base, shift=1):
    """Starts (x, y, z, d) in the best basins of the phase-free residual, best first.

    ``mismatch.phase_free_mismatch`` on a grid of two thirds of ``grid_steps`` diameters, each at
    the integer shifts of up to ``shift`` pixels around ``base`` (x, y, z: the box's) and half a
    pixel beside them in x (x following the brightest glare point's offset for
    ``box_reference="brightest"``), the other particles' own fringes as fixed images; its
    ``grid_candidates`` best local minima are refined by a bounded local search of the
    phase-free residual on all four parameters (unshifted, at their own position). Where
    ``P_dia``'s spectrum is swamped by noise or an aliased PI puts its best minimum on a wrong
    frequency, the likelihood with the fringe phase profiled out still ranks the right basin,
    and its start comes with the x, y that go with it (the PI's place moves with d).
    """
    lo, hi = st.d_range
    base = np.asarray(base, float)
    target = prob._power_target.reshape(prob.obs.shape)
    fixed = None if prob.background is None else prob.background.own[None]
    # a clipped pixel follows no linear model: the saturated ones are left out
    keep = None if prob.camera is None else prob.camera.keep.reshape(prob.obs.shape)

    def at(d, dy=0, dx=0):
        x = base[0] + _bright_shift(prob, d)
        if dx or dy:
            col, row = prob.system.to_pixels(x, base[1], base[2], prob.shape)
            x, y = prob.system.from_pixels(float(col) + dx, float(row) + dy, base[2], prob.shape)
            return np.array([float(x), float(y), base[2], d])
        return np.array([x, base[1], base[2], d])

    def value(p):
        return mismatch.phase_free_mismatch(_glare_fields(prob, p)[0], target, fixed, keep=keep)[0]

    # the phase-free residual varies on the scale of microns, not of a fringe-phase period: two
    # thirds of the grid of P_dia (on table 1's 28 outliers as many were left, 5, as with all of it)
    ds = np.linspace(lo, hi, max(2 * st.grid_steps // 3, 2))
    scanned = []
    # half-pixel steps in x too: the PI's place in x moves with d (tens of um of d per pixel
    # for the bubble preset), so an integer grid alone would put the minimum beside the truth
    ps = [at(d) for d in ds]
    # a few diameters per render call: the fields of a whole grid of a large window would
    # take hundreds of MB (per diameter: 2 moves of up to 4 glare points, complex128)
    chunk = max(1, _BATCH_BYTES // (8 * 16 * prob.obs.size))
    for c0 in range(0, ds.size, chunk):
        part = ps[c0:c0 + chunk]
        moves = [(0.0, at(d, 0, 0.5)[0] - p[0]) for d, p in zip(ds[c0:c0 + chunk], part)]
        for fields in _glare_fields_many(prob, part, moves):
            v, dy, dx = mismatch.phase_free_mismatch(np.array(fields), target, fixed, shift, keep)
            h = int(np.argmin(v))
            scanned.append((float(v[h]), int(dy[h]), int(dx[h]) + 0.5 * h))
    vals = np.array([v for v, _, _ in scanned])
    minima = _grid_minima(vals, st.grid_candidates)
    step = ds[1] - ds[0] if ds.size > 1 else hi - lo
    found = []
    for i in minima:
        _, dy, dx = scanned[i]
        p0 = np.clip(at(ds[i], dy, dx), prob.lower, prob.upper)
        a, b = prob.lower.copy(), prob.upper.copy()
        a[3], b[3] = max(lo, ds[i] - 2 * step), min(hi, ds[i] + 2 * step)
        p, f = _minimise(value, p0, a, b, "bobyqa", 40, 1e-4)
        found.append((min(f, vals[i]), p if f <= vals[i] else p0))
    return [p for _, p in sorted(found, key=lambda r: r[0])]


def _bright_shift(prob, d):
    """x offset (m) from the brightest glare point's image to the particle centre, for diameter d.

    A glare point at ``w`` (radii, along e_theta = -x) images at ``x_p - w d / 2``: the offset of
    the brightest one depends on the diameter. 0 unless ``box_reference="brightest"``. The glare
    points are the renderer's (``scattering.emitter_table``, cached), so the offset is the
    model's; the global searches ask for it at every diameter they try.
    """
    from .scattering import emitter_table

    if prob.st.box_reference != "brightest":
        return 0.0
    theta = float(prob.system.scattering_angle_at(prob.x_box, prob.z0))
    w, amp, valid = emitter_table(prob.system, [d], theta)
    if not valid[0].any():
        return 0.0
    k = int(np.argmax(np.where(valid[0], np.abs(amp[0]), -1.0)))
    return 0.5 * d * float(w[0, k])


def _recentre(prob, diameters):
    """Put the x guess at the particle centre for ``diameters[0]`` and widen the x bounds to
    cover the centre for every one of ``diameters`` (a box marking the brightest glare point's
    disc, ``box_reference="brightest"``); nothing for boxes centred on the particle."""
    shifts = [_bright_shift(prob, d) for d in diameters]
    prob.x0 = prob.x_box + shifts[0]
    prob.lower[0] = prob.x_box_bounds[0] + min(shifts)
    prob.upper[0] = prob.x_box_bounds[1] + max(shifts)


def _starts_for(prob, p, diameters):
    """Starts (x, y, z, d) at p for other diameters, each with x at its own particle centre.

    With a brightest-disc box the particle centre moves with d (``_bright_shift``); otherwise
    only d changes.
    """
    return [np.r_[p[0] + _bright_shift(prob, d) - _bright_shift(prob, p[3]), p[1:3], d] for d in diameters]


def _centroid_shifts(prob, ds, p):
    """x offsets (m) from the glare points' power centroid to the particle centre, for the
    diameters ``ds`` (K,) of a particle at p (x, y, z, d): (K,).

    The fringe-free image, which the position stage fits, puts the PI's disc at that
    centroid (glare point ``w`` images at ``x_p - w d / 2``), so a start at another diameter
    keeps the disc where it was only if x moves by the change of this offset.
    """
    from .scattering import emitter_table

    ds = np.atleast_1d(np.asarray(ds, dtype=np.float64))
    theta = float(prob.system.scattering_angle_at(p[0], p[2]))
    w, amp, valid = emitter_table(prob.system, ds, np.full(ds.size, theta))
    power = np.where(valid, np.abs(amp) ** 2, 0.0)
    total = power.sum(axis=1)
    return 0.5 * ds * np.divide((power * w).sum(axis=1), total, out=np.zeros_like(total), where=total > 0)


def _valley_starts(prob, st, p, diameters, known):
    """Starts (x, y, z, d) at p for other ``diameters``, each with x moved to keep p's disc in
    place (:func:`_centroid_shifts`), and the residual's basins along that valley
    (:func:`_valley_diameters`, without those near the ``known`` diameters)."""
    shifts = _centroid_shifts(prob, np.r_[diameters, p[3]], p)
    starts = [np.r_[np.clip(p[0] + sh - shifts[-1], prob.lower[0], prob.upper[0]), p[1:3], d]
              for sh, d in zip(shifts[:-1], diameters)]
    return starts + [np.r_[x, p[1:3], d] for x, d in _valley_diameters(prob, st, p, known)]


def _valley_diameters(prob, st, p, known):
    """Diameters of the best basins of the residual along the valley of a fixed disc, at p.

    ``P_dia`` can be flat over the whole diameter range for a small PI (few, aliased fringes:
    table 2 at +-5 px, isolated 143 um bubbles sized 212 um), while the residual still tells
    the fringe frequency. So the residual is sampled on the global search's diameter grid,
    x following the disc (:func:`_centroid_shifts`) and, at each grid diameter, the lowest of
    four fringe phases (quarter periods, one of them near the residual's branch minimum).
    Returns up to ``grid_candidates`` interior basins' (x, d), best first, without those within
    one grid step of ``known`` diameters. Not the grid's ends: a minimum there is the fringe-free
    disc of the smallest (or a fringe pattern past the largest) diameter, which in a frame beat a
    badly phased true basin in the short screening fits (table 2: two overlapped 211 and 250 um
    bubbles sized 20 um).
    """
    lo, hi = prob.lower[3], prob.upper[3]
    ds = np.linspace(lo, hi, st.grid_steps)
    per = _fringe_period(prob.system, p[3])
    if not per or ds.size < 2:
        return []
    trial = np.minimum((ds[:, None] + (per / 4) * np.arange(4)[None, :]).ravel(), hi)
    # one glare-point table for the trials and p's own diameter, the last entry
    shifts = _centroid_shifts(prob, np.r_[trial, p[3]], p)
    xs = np.clip(p[0] + shifts[:-1] - shifts[-1], prob.lower[0], prob.upper[0])
    pts = np.column_stack([xs, np.full(trial.size, p[1]), np.full(trial.size, p[2]), trial])
    vals = prob.p_residual_many(pts).reshape(ds.size, 4)
    best = vals.argmin(axis=1)
    step = ds[1] - ds[0]
    out = []
    for i in _grid_minima(vals.min(axis=1), st.grid_candidates + len(known) + 2):
        k = 4 * i + best[i]
        if 0 < i < ds.size - 1 and all(abs(trial[k] - d) > step for d in known):
            out.append((float(xs[k]), float(trial[k])))
    return out[:st.grid_candidates]


def _speckle_step(system, z):
    """Half the lateral speckle size in the object, ``lambda B_1(z) / (2 D_a)`` (m), at depth z.

    Two overlapping PIs interfere with a phase that turns by 2 pi when one particle moves by
    about a speckle, ``lambda B_1 / D_a`` (the lens's resolution in the reduced object
    distance), so the residual's basin in a particle's place is that narrow.
    """
    return 0.5 * system.wavelength * float(system.b1(z)) / system.aperture_diameter


def _speckle_grid(prob, k, z):
    """Values of parameter ``k`` (0: x, 1: y) over its interval, at most half a speckle apart
    (:func:`_speckle_step` at depth z), both ends included."""
    lo, hi = prob.lower[k], prob.upper[k]
    return np.linspace(lo, hi, max(int(np.ceil((hi - lo) / _speckle_step(prob.system, z))) + 1, 2))


def _scan_y(prob, p, starts):
    """``p`` (x, y, z, d) with the y of the lowest residual on a half-speckle grid over the y
    interval (p's own y among the trials), and ``starts`` each moved to that y where it lowers
    its residual.

    y does not turn the fringe phase (the glare points lie along x), so one scan at p's x, z
    and d finds the basin for every start; a start from the phase-free search keeps its own y
    where that is better.
    """
    ys = np.r_[_speckle_grid(prob, 1, p[2]), p[1]]
    trials = np.repeat(p[None], ys.size, axis=0)
    trials[:, 1] = ys
    y = float(ys[int(np.argmin(prob.p_residual_many(trials)))])
    if not starts:
        return np.r_[p[0], y, p[2:]], []
    moved = [np.r_[q[0], y, q[2:]] for q in starts]
    vals = prob.p_residual_many(np.array(list(starts) + moved)).reshape(2, -1)
    return np.r_[p[0], y, p[2:]], [m if v_m < v_q else np.asarray(q, float)
                                   for q, m, v_q, v_m in zip(starts, moved, *vals)]


def _scan_x(prob, p):
    """``p`` (x, y, z, d) moved to the lowest residual on a half-speckle grid of x over its
    interval, each x at four fringe phases (d + k period / 4, k < 4), p itself among the trials.

    The glare points lie along x, so x moves the fringes with the disc and the fringe phase
    that fits depends on x: a scan of x alone would put the disc where the fringes of the
    start's d line up.
    """
    per = _fringe_period(prob.system, p[3]) or 0.0
    xs = _speckle_grid(prob, 0, p[2])
    ds = np.clip(p[3] + (per / 4) * np.arange(4 if per else 1), prob.lower[3], prob.upper[3])
    trials = np.repeat(p[None], xs.size * ds.size + 1, axis=0)
    trials[:-1, 0] = np.repeat(xs, ds.size)
    trials[:-1, 3] = np.tile(ds, xs.size)
    return trials[int(np.argmin(prob.p_residual_many(trials)))].copy()


def _place_scans(prob, st, p, starts):
    """``p`` and ``starts`` after the y scan (``st.y_scan``) and then, for p, the x scan
    (``st.x_scan``): the residual polish's starts, (p, starts)."""
    if st.y_scan:
        p, starts = _scan_y(prob, p, starts)
    if _wide_box(prob, st.x_scan):
        p = _scan_x(prob, p)
    return p, starts


def _fringe_period(system, d):
    """Change of d (m) that turns the fringe phase by one period (relative glare-point phase).

    With more than two glare points, the shortest period of the pairs whose fringes have at
    least ``_PAIR_CONTRAST`` of the strongest pair's contrast (the product of their
    magnitudes): the residual's minima in d lie that far apart. The two strongest glare points
    alone can be a near-coincident pair with fringes tens of microns of d apart (bubbles below
    the critical angle, 60 deg: 30 um), while a weaker but well separated one sets a period of
    0.6 um. The glare points' phases are geometric optics (the Debye correction only scales
    their magnitudes), so the cached emitter table gives them.
    """
    from .scattering import emitter_table

    h = 1e-9
    theta = system.scattering_angle
    _, a1, v1 = emitter_table(system, [d], theta)
    _, a2, v2 = emitter_table(system, [d + h], theta)
    a1, a2 = a1[0][v1[0]], a2[0][v2[0]]
    if a1.size < 2 or a2.size != a1.size:
        return None
    i, j = np.triu_indices(a1.size, 1)
    contrast = np.abs(a1[i]) * np.abs(a1[j])
    rate = np.abs(np.angle(a2[i] * np.conj(a2[j]) * np.conj(a1[i] * np.conj(a1[j])))) / h
    rate = rate[(contrast >= _PAIR_CONTRAST * contrast.max()) & (rate > 0)]
    return float(2 * np.pi / rate.max()) if rate.size else None


def _polish(prob, st, p2):
    """Stage 3: pick the fringe branch in d by a scan, then a local search on all four parameters."""
    system = prob.system
    period = _fringe_period(system, p2[3])
    lo_all, hi_all = prob.lower.copy(), prob.upper.copy()
    if period is None or st.polish_scan_um == 0:
        starts = [p2]
    else:
        half = st.polish_scan_um * 1e-6
        ds = p2[3] + np.arange(-half, half + 1e-15, period / 4)
        ds = ds[(ds >= lo_all[3]) & (ds <= hi_all[3])]
        vals = np.array([prob.p_coherent(np.r_[p2[:3], d]) for d in ds]) if ds.size else np.array([])
        order = np.argsort(vals)[:1]
        starts = [np.r_[p2[:3], ds[k]] for k in order] or [p2]
    width = period / 3 if period else 0.5e-6

    def local(start, budget):
        lo, hi = lo_all.copy(), hi_all.copy()
        lo[3] = max(lo_all[3], start[3] - width)
        hi[3] = min(hi_all[3], start[3] + width)
        return _minimise(prob.p_coherent, np.clip(start, lo, hi), lo, hi, st.local_algorithm, budget, st.xtol)

    best_p, best_f = p2, prob.p_coherent(p2)
    for start in starts:
        p, fp = local(start, st.polish_evals)
        if fp < best_f:
            best_p, best_f = p, fp
    if period:
        # with x, y, z refined the neighbouring fringe branches compare fairly: a short local
        # search on each side, walking on while that is better
        for step in (-period, period):
            for _ in range(3):
                p, fp = local(best_p + np.array([0, 0, 0, step]), max(10, st.polish_evals // 3))
                if fp >= best_f:
                    break
                best_p, best_f = p, fp
    return best_p, best_f, width


def _gauss_newton_covariance(image, p, steps, obs, f_min):
    """Covariance of the parameters ``p`` from the residual's Gauss-Newton curvature.

    The model is ``a * image(p) + b``: gain and offset enter the Jacobian (central differences
    with ``steps``) as two more columns, so their correlation with the parameters is accounted
    for. The pixel variance is the residual's own, ``f_min`` times the snippet's total variance
    over the degrees of freedom (model error on real frames inflates it: the conservative side).

    Parameters
    ----------
    image : callable
        ``image(q)`` -> model snippet of shape (M, N) for parameters ``q`` of shape (K,).
    p : ndarray of shape (K,)
        Parameters at the best fit (SI units: m).
    steps : ndarray of shape (K,)
        Central-difference steps (m).
    obs : ndarray of shape (M, N)
        Observed snippet.
    f_min : float
        ``mismatch.residual_mismatch`` at ``p``.

    Returns
    -------
    ndarray of shape (K, K)
        Covariance (m^2); inf on the diagonal of a parameter the model image does not change with.
    """
    base = image(p)
    a, _ = mismatch.fit_gain_offset(base[None], obs)
    cols = []
    for i in range(p.size):
        dp = np.zeros(p.size)
        dp[i] = steps[i]
        cols.append(a[0] * (image(p + dp) - image(p - dp)).ravel() / (2 * steps[i]))
    jac = np.column_stack(cols + [base.ravel(), np.ones(base.size)])
    norm = np.linalg.norm(jac, axis=0)
    unseen = norm == 0
    norm[unseen] = 1
    jn = jac / norm
    free = obs - obs.mean()
    sigma2 = f_min * float((free * free).sum()) / max(base.size - jac.shape[1], 1)
    cov = sigma2 * np.linalg.pinv(jn.T @ jn) / np.outer(norm, norm)
    # a parameter the model image does not change with (a gain fitted to 0, a snippet the PI
    # leaves) is not measured at all, where the pseudo-inverse would call it exact
    cov[unseen, unseen] = np.inf
    return cov[:p.size, :p.size]


def _difference_steps(lower, upper, periods):
    """Finite-difference steps (..., 4) (m) of (x, y, z, d): a thousandth of the search interval
    (1e-9 m where it is empty) and a twentieth of the fringe period ``periods`` (..., m; None
    or 0: 1 um) in d."""
    span = np.asarray(upper, float) - np.asarray(lower, float)
    steps = np.empty(span.shape)
    steps[..., :3] = 1e-3 * np.where(span[..., :3] > 0, span[..., :3], 1e-6)
    per = np.array([p or 1e-6 for p in np.ravel(np.asarray(periods, dtype=object))], float)
    steps[..., 3] = per.reshape(span.shape[:-1]) / 20
    return steps


def _fisher_covariance(prob, p, f_min, period):
    """Covariance (4, 4) of (x, y, z, d) of one particle (:func:`_gauss_newton_covariance`)."""
    steps = _difference_steps(prob.lower, prob.upper, period)
    return _gauss_newton_covariance(lambda q: prob._render(q, "intensity"), p, steps, prob.obs, f_min)


def _polish_residual(prob, st, p2, alternatives=()):
    """Stage 3 on the likelihood: start scan, best branch, its neighbours, their weights.

    ``alternatives`` are starts (x, y, z, d) in other basins of the global search, screened by a short fit
    each. Returns (estimate, uncertainty dict, d width of a branch).
    """
    fun = prob.p_residual
    lo_all, hi_all = prob.lower, prob.upper
    periods = {}

    def period_at(d):
        # the period changes by parts in 1e3 over the search: one glare-point solve per basin
        key = round(d / 10e-6)
        if key not in periods:
            periods[key] = _fringe_period(prob.system, d)
        return periods[key]

    def scan(p):
        """Best start on a quarter-period grid in d around p (the fringe phase picks the branch)."""
        per = period_at(p[3])
        if not per or st.polish_scan_um == 0:
            return p
        half = st.polish_scan_um * 1e-6
        ds = p[3] + np.arange(-half, half + 1e-15, per / 4)
        ds = ds[(ds >= lo_all[3]) & (ds <= hi_all[3])]
        if not ds.size:
            return p
        vals = prob.p_residual_many(np.column_stack([np.broadcast_to(p[:3], (ds.size, 3)), ds]))
        return np.r_[p[:3], ds[int(np.argmin(vals))]]

    def lattice(p):
        """Best start on a (z, d) lattice over the whole z interval.

        The residual's minima form a lattice: one fringe-phase period apart in d, with z
        shifting from branch to branch, and the start's z (stage 1, fringe-free image) can be
        biased by several branches where PIs overlap. So z is sampled over its interval and, at
        each z, d along the valley of constant fringe frequency (d ~ |B_tot(z)|) at quarter
        periods over one full period: every branch and fringe phase is seen once.
        """
        per = period_at(p[3])
        if not per:
            return p
        n_z = int(min(max(np.ceil((hi_all[2] - lo_all[2]) / (prob.system.dz_per_pixel(p[2]) / 8)), 3), 40))
        zs = np.linspace(lo_all[2], hi_all[2], n_z)
        b0 = abs(float(prob.system.b_tot(p[2])))
        pts = [np.r_[p[:2], z, p[3] * abs(float(prob.system.b_tot(z))) / b0 + k * per / 4]
               for z in zs for k in range(-2, 2)]
        pts = [q for q in pts if lo_all[3] <= q[3] <= hi_all[3]] or [p]
        vals = prob.p_residual_many(pts)
        best = [pts[i] for i in np.argsort(vals)[:3]]
        fits = [local(q, max(10, st.polish_evals // 4)) for q in best]
        return min(fits, key=lambda r: r[1])[0]

    def local(p0, budget):
        per = period_at(p0[3])
        w = per / 3 if per else 0.5e-6
        lo, hi = lo_all.copy(), hi_all.copy()
        lo[3] = max(lo_all[3], p0[3] - w)
        hi[3] = min(hi_all[3], p0[3] + w)
        if st.polish_local == "lm":
            return _levenberg_marquardt(prob, np.clip(p0, lo, hi), lo, hi, budget, st.xtol)
        return _minimise(fun, np.clip(p0, lo, hi), lo, hi, st.local_algorithm, budget, st.xtol)

    start = lattice(scan(p2)) if st.lattice else scan(p2)
    if alternatives:
        screened = [local(start, max(10, st.polish_evals // 3))]
        screened += [local(scan(np.clip(q, lo_all, hi_all)), max(10, st.polish_evals // 3)) for q in alternatives]
        start = min(screened, key=lambda r: r[1])[0]
    period = period_at(start[3])
    width = period / 3 if period else 0.5e-6
    best_p, best_f = local(start, st.polish_evals)
    f2 = fun(p2)
    if f2 < best_f:
        best_p, best_f = p2, f2
    rng = np.random.default_rng(st.seed)
    for _ in range(st.ensemble):
        jitter = rng.uniform(-0.03, 0.03, 4) * (hi_all - lo_all)
        jitter[3] = rng.uniform(-0.5, 0.5) * width
        p, fp = local(np.clip(best_p + jitter, lo_all, hi_all), st.polish_evals // 2)
        if fp < best_f:
            best_p, best_f = p, fp
    cands = [(best_p, best_f)]
    n_eff = max(prob.obs.size - 6, 1)
    if period and st.branches > 0:
        budget = max(10, st.polish_evals // 2)
        descent = _BRANCH_DESCENT if _wide_box(prob, st.wide_box_search) else 0
        f_low = min(f for _, f in cands)
        for sgn in (-1.0, 1.0):
            prev, step = best_p, np.array([0, 0, 0, sgn * period])
            k, limit = 0, st.branches + 3
            while k < limit:
                k += 1
                guess = prev + step
                # a branch just beyond the d bound is the bound itself (d at d_min or d_max)
                if not lo_all[3] - period / 2 < guess[3] < hi_all[3] + period / 2:
                    break
                p, fp = local(np.clip(guess, lo_all, hi_all), budget)
                if fp < f_low and limit < st.branches + 3 + descent:
                    # better than every branch so far: the fringe frequency's minimum lies further
                    # on (table 2, +-5 px: 29 branches off, each 0.04 % lower), so walk on
                    limit += 1
                cands.append((p, fp))
                f_low = min(f_low, fp)
                # the next branch continues along the valley the last step found (z moves with d)
                step, prev = p - prev, p
                f_best = max(f_low, 1e-300)
                if k >= st.branches and (fp - f_best) / f_best * n_eff > st.branch_dchi2:
                    break
    ps = np.array([c[0] for c in cands])
    fs = np.array([c[1] for c in cands])
    i_map = int(np.argmin(fs))
    f_min = max(fs[i_map], 1e-300)
    w = np.exp(-0.5 * n_eff * (fs - fs[i_map]) / f_min)
    w /= w.sum()
    mean = w @ ps
    final = mean if st.estimate == "mean" else ps[i_map]
    try:
        within = np.diag(_fisher_covariance(prob, ps[i_map], f_min, period))
    except np.linalg.LinAlgError:
        within = np.full(4, np.nan)
    between = w @ (ps - final) ** 2
    spread = np.sqrt(np.abs(within) + between)
    return final, dict(zip("xyzd", (float(v) for v in spread))), width


@one_blas_thread
def fit_particle(image, system, box, *, box_uncertainty_px=1.0, **settings):
    """Recover (x, y, z, d) of one bubble or droplet from its image and a detection box.

    Parameters
    ----------
    image : ndarray of shape (M, N)
        Observed frame (intensity by default; see ``observable``).
    system : OpticalSystem
        The optical set-up the frame was recorded with.
    box : Box
        Detection: PI centre and diameter (pixels).
    box_uncertainty_px : float
        Half-width of the interval (pixels) the box's centre and diameter are trusted to; the
        local searches are bounded by it (paper: 1 and 5 px).
    **settings
        Fields of :class:`FitSettings`.

    Returns
    -------
    ParticleFit

    Examples
    --------
    >>> import ipicl
    >>> from ipicl import presets
    >>> s = presets.bubble_tank()
    >>> img = ipicl.render(s, ipicl.Particles(1e-4, -5e-5, 5e-3, 100e-6), shape=(160, 160))
    >>> col, row = s.to_pixels(1e-4, -5e-5, 5e-3, (160, 160))
    >>> box = ipicl.Box(float(col) + 0.6, float(row) - 0.4, s.d_pi(5e-3) / s.pixel_pitch + 0.5)
    >>> fit = ipicl.fit_particle(img, s, box, ensemble=0)
    >>> abs(fit.d - 100e-6) < 1e-6
    True
    """
    t0 = time.perf_counter()
    st = FitSettings(**settings)
    _check_system(system, st)
    img = _check_image(image)
    if not isinstance(box, Box):
        raise ValueError(f"box must be an ipicl.Box (x_px, y_px, d_px), got {type(box).__name__}")
    u = _box_uncertainty(box_uncertainty_px, [box])
    prob = _Problem(img, system, box, u, st)
    return _solve(prob, st, t0)


def _check_system(system, st):
    """A ValueError unless ``system`` is an ``OpticalSystem`` whose scattering model holds every
    diameter of ``st.d_range``: otherwise each particle would fail alone, with the model's
    message on size parameters in place of the setting's name."""
    from .optics import OpticalSystem
    from .scattering.glare import _X_MAX, _X_MIN

    if not isinstance(system, OpticalSystem):
        raise ValueError(f"system must be an ipicl.OpticalSystem, got {type(system).__name__}")
    per_x = system.wavelength / (np.pi * system.n_medium)
    lo, hi = _X_MIN * per_x, _X_MAX * per_x
    if not lo <= st.d_range[0] < st.d_range[1] <= hi:
        raise ValueError(f"d_range must lie within [{lo:.4g}, {hi:.4g}] m for this system (size parameters "
                         f"pi d n_medium / wavelength from {_X_MIN:g} to {_X_MAX:g}, where the scattering model "
                         f"holds), got {st.d_range!r}")


def _check_number(name, value, bound, unit):
    """``value`` as a float where it is a finite real number (not a bool, not a string) with
    ``bound`` (``"> 0"`` or ``">= 0"``); else a ValueError naming ``name``, its range and ``unit``."""
    if not (_real(value) and (value > 0 if bound == "> 0" else value >= 0)):
        raise ValueError(f"{name} must be a finite number {bound} ({unit}), got {value!r}")
    return float(value)


def _box_uncertainty(value, boxes):
    """``value`` as a float where it is a valid box uncertainty (pixels) for every box of ``boxes``
    (``ipicl.Box``): a finite real number > 0, below ``d_px / 2 + 50`` of each; else a ValueError
    naming it."""
    value = _check_number("box_uncertainty_px", value, "> 0", "pixels")
    wide = [i for i, b in enumerate(boxes) if not value < 0.5 * b.d_px + 50]
    if wide:
        raise ValueError(f"box_uncertainty_px must be below d_px / 2 + 50 of every box (pixels), got {value!r}; "
                         f"box {wide[0]} has d_px {boxes[wide[0]].d_px!r}")
    return value


def _solve(prob, st, t0, start=None, refine_only=False, rescreen=False):
    """Run the stages on a prepared problem.

    ``start`` (x, y, z, d) replaces the box guess (the global d search then runs at that
    position); ``refine_only`` runs only the last stage from ``start``, with ``rescreen`` the
    global diameter search's other basins at ``start`` as its alternatives.
    """
    if start is None:
        initial = dict(x=prob.x0, y=prob.y0, z=prob.z0)
    else:
        initial = dict(zip("xyzd", (float(v) for v in start)))
    try:
        if start is not None:
            start = np.asarray(start, float)
            _recentre(prob, [start[3]])
        if refine_only and start is not None and st.polish:
            p0 = np.clip(start, prob.lower, prob.upper)
            others = []
            if rescreen and st.polish_functional == "residual":
                found = [d for d in _global_diameter(prob, st, base=p0[:3]) if abs(d - p0[3]) > 1e-6]
                _recentre(prob, [p0[3]] + found)
                # not the phase-free basins: on 5 table-2 frames they changed no outlier here and
                # cost a quarter of the frame's time (15 s of 67)
                if _wide_box(prob, st.wide_box_search):
                    others = _valley_starts(prob, st, p0, found, found + [p0[3]])
                else:
                    others = _starts_for(prob, p0, found)
                if _wide_box(prob, st.refit_scans):
                    p0, others = _place_scans(prob, st, p0, others)
            return _finish(prob, st, t0, initial, *_refine(prob, st, p0, alternatives=others))
        if start is None:
            cands = _global_diameter(prob, st)
            # the x bounds cover the particle centre whichever candidate is right
            _recentre(prob, cands)
            initial["x"] = prob.x0
            p0 = np.array([prob.x0, prob.y0, prob.z0, cands[0]])
        else:
            p0 = np.clip(start, prob.lower, prob.upper)
            # the background may have changed since start was found: search d again there
            found = [float(p0[3])] + _global_diameter(prob, st, base=p0[:3])
            cands = sorted(found, key=lambda d: prob.p_dia(np.r_[p0[:3], d]))
            p0[3] = cands[0]
        d_glob = float(p0[3])
        initial["d"] = d_glob
        # keep d in the basin the global search found: P_pos barely sees d, and P_dia of an aliased
        # PI has neighbouring minima a local search would wander into
        reach = 2 * (st.d_range[1] - st.d_range[0]) / max(st.grid_steps - 1, 1)
        lo1, hi1 = prob.lower.copy(), prob.upper.copy()
        lo1[3], hi1[3] = max(lo1[3], d_glob - reach), min(hi1[3], d_glob + reach)
        p1, _ = _minimise(prob.p_pos, p0, lo1, hi1, st.local_algorithm, st.stage1_evals, st.xtol)
        if st.polish and st.polish_functional == "residual":
            # the likelihood refines z and d itself (stage 2 measured to change nothing) and
            # decides between the global search's other basins, which P_dia ranks less reliably;
            # d restarts from the global search's value moved along the valley of constant fringe
            # frequency (d / |B_tot(z)|) to stage 1's z, which P_pos cannot improve on
            scale = abs(float(prob.system.b_tot(p1[2])) / float(prob.system.b_tot(p0[2])))
            ds = [min(max(d * scale, prob.lower[3]), prob.upper[3]) for d in cands]
            p2 = np.r_[p1[:3], ds[0]]
            extra = [d for d in ds[1:] if abs(d - ds[0]) > 1e-6]
            if _wide_box(prob, st.wide_box_search):
                # stage 1 placed the fringe-free disc for its own diameter: another diameter's x
                # keeps that disc in place (table 2, +-5 px: 209 um bubbles sized 108 um, their
                # true basin screened from the x of the wrong one, 30 um off)
                # (the valley's basins from stage 1's own diameter, which its x goes with)
                others = _valley_starts(prob, st, p1, extra, ds)
            else:
                others = _starts_for(prob, p2, extra)
            # the phase-free likelihood's basins, each with its own place (box start: the shifts
            # cover the box's uncertainty)
            if st.phase_free:
                others += _phase_free_candidates(prob, st, [prob.x_box, prob.y0, prob.z0],
                                                 shift=int(np.ceil(prob.u)))
            p2, others = _place_scans(prob, st, p2, others)
            final, unc = _refine(prob, st, p2, alternatives=others)
            return _finish(prob, st, t0, initial, final, unc)
        x, y = p1[0], p1[1]

        def stage2(v):
            p = np.array([x, y, v[0], v[1]])
            return prob.p_pos(p) + prob.p_dia(p)

        zd_lo, zd_hi = lo1[2:], hi1[2:]
        zd, f2 = _minimise(stage2, [p1[2], d_glob], zd_lo, zd_hi, st.local_algorithm, st.stage2_evals, st.xtol)
        final = np.array([x, y, zd[0], zd[1]])
        unc = dict(x=float("nan"), y=float("nan"), z=float("nan"), d=float("nan"))
        if st.polish:
            final, unc = _refine(prob, st, final)
        elif st.ensemble > 0:
            rng = np.random.default_rng(st.seed)
            runs = [zd]
            span = zd_hi - zd_lo
            for _ in range(st.ensemble):
                start = np.clip(zd + rng.uniform(-0.05, 0.05, 2) * span, zd_lo, zd_hi)
                v, f = _minimise(stage2, start, zd_lo, zd_hi, st.local_algorithm, st.stage2_evals // 2, st.xtol)
                runs.append(v)
                if f < f2:
                    f2, zd = f, v
            final = np.array([x, y, zd[0], zd[1]])
            spread = np.array(runs).std(axis=0, ddof=1)
            unc.update(z=float(spread[0]), d=float(spread[1]))
    except Exception as exc:  # a failed particle is reported, never silently dropped
        return _failed(prob, st, t0, initial, exc)
    return _finish(prob, st, t0, initial, final, unc)


def _failed(prob, st, t0, initial, exc):
    return ParticleFit(initial["x"], initial["y"], initial["z"], initial.get("d", float(np.mean(st.d_range))),
                       "failed", dict(x=np.nan, y=np.nan, z=np.nan, d=np.nan), {}, prob.evals,
                       time.perf_counter() - t0, initial, f"{type(exc).__name__}: {exc}")


def _refine(prob, st, final, alternatives=()):
    """Stage 3 (and, for the SSIM polish, its ensemble of perturbed restarts): (parameters, uncertainty)."""
    if st.polish_functional == "residual":
        final, unc, _ = _polish_residual(prob, st, final, alternatives)
        return final, unc
    unc = dict(x=float("nan"), y=float("nan"), z=float("nan"), d=float("nan"))
    rng = np.random.default_rng(st.seed)
    final, f3, width = _polish(prob, st, final)
    runs = [final]
    for _ in range(st.ensemble):
        span = prob.upper - prob.lower
        jitter = rng.uniform(-0.03, 0.03, 4) * span
        jitter[3] = rng.uniform(-0.5, 0.5) * width
        start = np.clip(final + jitter, prob.lower, prob.upper)
        lo, hi = prob.lower.copy(), prob.upper.copy()
        lo[3], hi[3] = max(lo[3], final[3] - width), min(hi[3], final[3] + width)
        v, f = _minimise(prob.p_coherent, start, lo, hi, st.local_algorithm, st.polish_evals // 2, st.xtol)
        runs.append(v)
        if f < f3:
            f3, final = f, v
    if st.ensemble > 0:
        spread = np.array(runs).std(axis=0, ddof=1)
        unc = dict(zip("xyzd", (float(v) for v in spread)))
    return final, unc


def _glare_point_count(system, p):
    """Glare points (above the renderer's threshold) of the particle at p (x, y, z, d)."""
    from .scattering import emitter_table

    theta = float(system.scattering_angle_at(p[0], p[2]))
    return int(emitter_table(system, [p[3]], theta)[2].sum())


#: Below this significance (noise sigma) a fitted particle gets the status ``"low_signal"``: the
#: usual 5 sigma of a detection.
LOW_SIGNIFICANCE = 5.0


def significance(f_without, f_with, n_pixels):
    """How many noise sigma a particle's image stands out of a snippet: sqrt of its chi-square gain.

    With white pixel noise, ``residual_mismatch`` is the residual sum of squares over a fixed
    total; the noise variance is estimated from the fit with the particle (``n - 6`` degrees of
    freedom: 4 parameters, gain and offset), so the chi-square gain of adding the particle is
    ``(f_without - f_with) / f_with * (n - 6)``.

    Parameters
    ----------
    f_without, f_with : float
        ``residual_mismatch`` of the model without and with the particle, in [0, 1].
    n_pixels : int
        Pixels of the snippet.

    Returns
    -------
    float
        Significance (noise sigma), >= 0; inf for a noise-free exact fit.

    Examples
    --------
    >>> round(significance(1.0, 0.5, 106), 1)   # halving the residual of 100 + 6 pixels: 10 sigma
    10.0
    """
    gain = max(float(f_without) - float(f_with), 0.0)
    if gain == 0.0:
        return 0.0
    if f_with <= 0:
        return float("inf")
    return float(np.sqrt(gain / float(f_with) * max(int(n_pixels) - 6, 1)))


def _within_bounds(unc, lower, upper):
    """``unc`` (dict of x, y, z, d standard deviations, m) at most the standard deviation of a
    uniform spread over the search interval [lower, upper] (4,), which bounds the estimate: a
    curvature that barely constrains a parameter (d of a PI without fringes: 0.36 m, x with it)
    does not spread it beyond the interval; and that, where no estimate was made (nan)."""
    cap = (np.asarray(upper, float) - np.asarray(lower, float)) / np.sqrt(12.0)
    return dict(unc, **{k: float(np.fmin(unc.get(k, np.nan), c)) for k, c in zip("xyzd", cap)})


def _finish(prob, st, t0, initial, final, unc):
    try:
        p_pos = prob.p_pos(final)
        p_dia = prob.p_dia(final)
        p_coh = prob.p_coherent(final) - p_dia
        img = prob._render(final, "intensity")[None]
        # what p_residual computes, from the one render the structure test reads too
        p_res = float(prob._residual(img)[0])
        structure = mismatch.residual_structure(mismatch._residual_rows(img, prob.snip)[0].reshape(prob.obs.shape))
    except Exception as exc:
        return _failed(prob, st, t0, initial, exc)
    sig = significance(prob.p_residual_others(), p_res, prob.obs.size)
    status, message = "ok", ""
    span = prob.upper - prob.lower
    on_bound = (np.abs(final - prob.lower) < 1e-3 * span) | (np.abs(final - prob.upper) < 1e-3 * span)
    poor = -p_coh < 0.05
    names = tuple(n for n, b in zip("xyzd", on_bound) if b)
    if sig < LOW_SIGNIFICANCE:
        # the snippet barely shows the particle: any bound or poor fit follows from that
        status, message = "low_signal", (f"the particle explains the snippet at {sig:.1f} noise sigma "
                                         f"(< {LOW_SIGNIFICANCE:g})")
    elif _glare_point_count(prob.system, final) < 2:
        status, message = "no_fringes", ("one glare point at this scattering angle and diameter: the PI has "
                                          "no fringes, so d is not measured (its place moves with d as x does)")
    elif on_bound.any():
        # the bound is the likelier cause of a poor fit too: report it first
        status, message = "at_bound", f"{', '.join(names)} on the bound of the search interval"
        if on_bound[3]:
            # d's interval is the setting, not the box: a wider box would not free it
            message += f" (d: d_range {st.d_range[0] * 1e6:g}-{st.d_range[1] * 1e6:g} um)"
        if poor:
            message += f"; SSIM of the fitted image {-p_coh:.2f} < 0.05"
    elif poor:
        status, message = "poor_fit", f"SSIM of the fitted image {-p_coh:.2f} < 0.05"
    unc = _within_bounds(unc, prob.lower, prob.upper)
    return ParticleFit(float(final[0]), float(final[1]), float(final[2]), float(final[3]), status, unc,
                       dict(position=p_pos, diameter=p_dia, coherent=p_coh, total=p_pos + p_dia, residual=p_res,
                            significance=sig, structure=structure), prob.evals,
                       time.perf_counter() - t0, initial, message, names)
