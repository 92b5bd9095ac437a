"""Dense frames: many overlapping particles solved together (paper section 5, restructured).

The paper optimises all 4N parameters of a frame at once. Here:

* **Overlap clusters.** Particles whose PI footprints (box disc grown by a margin) do not touch
  are independent: the frame splits into connected components, each solved on its own. A
  particle whose snippet window holds part of another cluster's PI is then refitted with that
  PI in its background (``_boundary_pass``).
* **Cached fields.** Inside a cluster one particle moves at a time; the complex field and the
  no-interference image of all the others are rendered once on that particle's window and kept,
  so one evaluation re-renders a single particle (``_Background``).
* **Schedule.** Particles are fitted brightest first (a dim PI next to a bright one is fitted
  with the bright one already in the model); a second sweep refits each particle's final stage
  with all the others in place from its previous estimate, the global diameter search's other
  basins screened again (the background changed); further sweeps run only the final stage, a
  Gauss-Seidel polish of the cluster, and screen again the particles whose last screening
  moved them to another basin (the basins were screened at the old place).
* **Joint polish.** Last, a cluster of up to ``joint_max`` particles is refined on all its 4N
  parameters and the phases of its couplings at once, by Levenberg-Marquardt on the residual of
  the cluster's window (each d held to its fringe branch), and each particle's neighbouring
  fringe branches are tried again with its neighbours in place: one-at-a-time sweeps stop where
  two overlapping particles would have to move together.
* **Restarts where the model falls short.** A particle whose snippet the cluster's model leaves
  unexplained at the frame's pixel noise (``frame_noise_var``, a chi-square excess above
  ``RESTART_SIGMA``) is searched again from its box with the others in place, kept where the
  cluster's residual drops (``_restart_cluster``, where the model explains the frame's typical
  particle; and in the boundary pass).
* **Scheduling.** Clusters run largest first on the worker processes; a solved cluster's
  restarts start as soon as the frame's gate for them is decided, ahead of the clusters not yet
  started, and the boundary pass's refits run side by side where neither holds the other in its
  background. Every task depends only on what it is given, so the result is that of one process.
"""

import concurrent.futures
import contextlib
from dataclasses import dataclass, replace
import functools
import time

import numpy as np

from . import mismatch
from .box import Box
from ._noise import difference_noise, quantisation_step
from ._parallel import one_blas_thread, process_pool
from .fit import (FitSettings, ParticleFit, _Problem, _check_image, _difference_steps, _finish, _fringe_period,
                  _box_uncertainty, _check_number, _check_system, _gauss_newton_covariance, _integer, _solve,
                  _within_bounds, piston_phase, snippet_window)
from .render import abs2, footprints, render, render_each
from .scene import Emitters, Particles

__all__ = ["fit_frame", "FrameFit", "overlap_clusters"]


def overlap_clusters(boxes, margin_px=4.0):
    """Connected components of the boxes' discs, each grown by ``margin_px``.

    Parameters
    ----------
    boxes : sequence of Box
    margin_px : float
        Growth of each disc's radius (pixels): box uncertainty plus diffraction rings.

    Returns
    -------
    list of list of int
        Indices into ``boxes``, each cluster sorted ascending, clusters by their first index.

    Examples
    --------
    >>> from ipicl import Box
    >>> overlap_clusters([Box(10, 10, 10), Box(18, 10, 10), Box(100, 100, 10)])
    [[0, 1], [2]]
    """
    n = len(boxes)
    parent = list(range(n))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    touching = _touching(boxes, margin_px)
    for i in range(n):
        for j in np.nonzero(touching[i, i + 1:])[0] + i + 1:
            parent[find(int(j))] = find(i)
    groups = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(i)
    return sorted(groups.values(), key=lambda g: g[0])


#: Growth (pixels) of a box disc beyond the box uncertainty for the clustering: diffraction rings.
_RING_MARGIN_PX = 4.0


def _touching(boxes, margin_px):
    """(N, N) bool: whether the discs of two boxes, each grown by ``margin_px``, touch."""
    xy = np.array([[b.x_px, b.y_px] for b in boxes], float).reshape(-1, 2)
    r = np.array([0.5 * b.d_px + margin_px for b in boxes])
    dist = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
    return dist < r[:, None] + r[None, :]


@dataclass
class _Background:
    """The fixed particles on one window: their field, its power, the no-interference image and
    the sum of their own intensities (each particle's fringes, no cross-interference)."""

    field: np.ndarray
    power: np.ndarray
    incoherent: np.ndarray
    own: np.ndarray


def _background(system, shape, window, others, st, coupling=None):
    """Cached images of ``others`` on ``window``; None when no footprint reaches the window.

    Each particle's field enters with its piston phase (``fit.piston_phase``) replaced by its
    entry of ``coupling`` (complex, ``A exp(i psi)``: its fitted amplitude and phase; default:
    the field as rendered). The glare points are computed once and only the emitters whose
    footprint reaches the window are rendered.
    """
    em = others.emitters(system)
    col, row, rc, rr = footprints(system, em, shape)
    r0, c0, nr, nc = window
    reach = (col + rc >= c0) & (col - rc <= c0 + nc - 1) & (row + rr >= r0) & (row - rr <= r0 + nr - 1)
    if not reach.any():
        return None
    amp = em.amplitude[reach]
    if coupling is not None:
        coupling = np.asarray(coupling, complex)
        # the amplitude scales the no-interference image too: put it on the glare points
        amp = amp * np.abs(coupling)[em.group[reach]]
    em = Emitters(em.x[reach], em.y[reach], em.z[reach], amp, em.group[reach])
    kw = dict(window=window, precision=st.precision, backend=st.backend, queue=st.queue, terms=st.terms)
    mode = "incoherent_intensity" if st.observable == "intensity" else "incoherent_modulus"
    present, local = np.unique(em.group, return_inverse=True)
    fields = render_each(system, Emitters(em.x, em.y, em.z, em.amplitude, local), shape, mode="field", **kw)
    own = field = 0
    for g, f in zip(present, fields):
        # (own + re^2) + im^2, in that order: the rounding of the sum as it always was
        own = own + np.multiply(f.real, f.real)
        own += np.multiply(f.imag, f.imag)
        if coupling is not None:
            f = f * np.exp(1j * (np.angle(coupling[g]) - piston_phase(system, others.x[g], others.z[g])))
        field = field + f
    return _Background(field, abs2(field), render(system, em, shape, mode=mode, **kw), own)


@dataclass
class FrameFit:
    """Result of :func:`fit_frame`.

    Attributes
    ----------
    particles : Particles
        Fitted x, y, z, d (m), in the order of the boxes.
    status : list of str
        Per particle, as :class:`ipicl.fit.ParticleFit.status`.
    uncertainty : dict of str to ndarray of shape (N,)
        Per-parameter spread (m).
    fits : list of ParticleFit
        The final fit of each particle.
    clusters : list of list of int
        The overlap clusters solved independently.
    seconds : float
        Wall time of the frame.
    timings : dict
        ``"clusters"``: wall seconds of each cluster's solve; ``"restarts"``: of each cluster
        whose unexplained particles were searched again from their boxes; ``"boundary"``: of
        the refits of particles whose window holds another cluster's PI (split frames of
        several clusters).
    amplitude : ndarray of shape (N,)
        Fitted field amplitude of each particle relative to the modelled one (1 unless
        ``free_amplitude``; relative to the others of its cluster; nan where it failed).
    """

    particles: Particles
    status: list
    uncertainty: dict
    fits: list
    clusters: list
    seconds: float
    timings: dict
    amplitude: np.ndarray = None


def _brightness(image, box):
    rows, cols = image.shape
    r = max(1, int(0.35 * box.d_px))
    r0, r1 = max(0, int(box.y_px) - r), min(rows, int(box.y_px) + r + 1)
    c0, c1 = max(0, int(box.x_px) - r), min(cols, int(box.x_px) + r + 1)
    patch = image[r0:r1, c0:c1]
    return float(patch.mean()) if patch.size else 0.0


class _Joint:
    """A cluster's common window, its observed snippet, the bounds of its 4N parameters, and the
    model image of all its particles together.

    Each particle's field enters with its fitted amplitude and phase (``coupling``: a complex
    number per particle index) in place of its piston phase, held fixed.
    """

    def __init__(self, img, system, boxes, cluster, coupling, st, u, held=()):
        probs = [_Problem(img, system, boxes[i], u, st) for i in cluster]
        wins = [p.window for p in probs]
        r0, c0 = min(w[0] for w in wins), min(w[1] for w in wins)
        r1, c1 = max(w[0] + w[2] for w in wins), max(w[1] + w[3] for w in wins)
        self.window = (r0, c0, r1 - r0, c1 - c0)
        self.obs = img[r0:r1, c0:c1]
        self.camera = mismatch.Saturation.of(self.obs, st.saturation)
        self.lower = np.array([p.lower for p in probs])
        self.upper = np.array([p.upper for p in probs])
        self.beta = [coupling[i] for i in cluster]
        self.system, self.st, self.shape = system, st, img.shape
        self._kw = dict(window=self.window, precision=st.precision, backend=st.backend, queue=st.queue,
                        terms=st.terms)
        # which particles' box discs (grown as for the clustering) touch which
        touching = _touching([boxes[i] for i in cluster], u + _RING_MARGIN_PX)
        self.neighbours = [list(np.nonzero(row)[0]) for row in touching]
        self.fixed = None
        if len(held):
            # particles of the cluster held in place: their field (couplings applied) on the window
            rows, betas = np.array([e for e, _ in held], float), [b for _, b in held]
            bg = _background(system, img.shape, self.window, Particles(*rows.T), st, betas)
            if bg is not None:
                self.fixed = bg.field

    def field(self, row):
        """Field (M, N), complex, of one particle (x, y, z, d) on the window, as rendered."""
        x, y, z, d = row
        return render(self.system, Particles(x, y, z, d), self.shape, mode="field", **self._kw)

    def fields(self, rows):
        """Fields (K, M, N), complex, of the particles (x, y, z, d) of ``rows`` (K, 4), each alone
        on the window: one batched render (:func:`ipicl.render_each`)."""
        return render_each(self.system, Particles._built(np.asarray(rows, float)), self.shape, mode="field",
                           **self._kw)

    def image(self, v, fields=None, beta=None):
        """Model of the window for the rows (x, y, z, d) of ``v`` (flat or (N, 4)); ``fields``:
        their :meth:`field`, where already rendered; ``beta``: couplings (N,) in place of
        :attr:`beta`. As the camera records it, where the window holds saturated pixels."""
        rows = np.reshape(v, (-1, 4))
        beta = self.beta if beta is None else beta
        f = 0 if self.fixed is None else self.fixed
        for k, (x, y, z, d) in enumerate(rows):
            fk = self.field(rows[k]) if fields is None else fields[k]
            f = f + fk * (beta[k] * np.exp(-1j * piston_phase(self.system, x, z)))
        sim = abs2(f)
        sim = np.sqrt(sim) if self.st.observable == "modulus" else sim
        return sim if self.camera is None else self.camera(sim)

    def residual(self, v, beta=None):
        return mismatch.residual_mismatch(self.image(v, beta=beta), self.obs)


def _branch_bounds(joint, est, periods):
    """The cluster's bounds (N, 4), each d held within a third of its fringe period of its estimate."""
    lower, upper = joint.lower.copy(), joint.upper.copy()
    for k, (d, per) in enumerate(zip(est[:, 3], periods)):
        per = per or 1e-6
        lower[k, 3], upper[k, 3] = max(lower[k, 3], d - per / 3), min(upper[k, 3], d + per / 3)
    return lower, upper


def _joint_lm(joint, start, beta, iterations=15, move=None):
    """Levenberg-Marquardt on the cluster's window: all 4N parameters and the N coupling phases.

    The residual ``obs - a |sum_k beta_k f_k|^2 - b`` is a smooth least-squares problem in the
    particles' parameters, the phases of their couplings ``beta_k`` and the gain and offset, so a
    Gauss-Newton step moves overlapping particles together where one-at-a-time searches and a
    derivative-free search on 4N parameters stall. The Jacobian of a particle's parameter needs
    only that particle's field (central differences); a phase's column is analytic. Each d stays
    on its fringe branch (``_branch_bounds``); steps are projected onto the bounds.

    Parameters
    ----------
    joint : _Joint
    start : ndarray of shape (N, 4)
        Estimates (x, y, z, d) (m) to start from.
    beta : ndarray of shape (N,), complex
        Couplings to start from; their amplitudes are held, their phases fitted.
    iterations : int
        Most Jacobians computed.
    move : sequence of int, optional
        The particles whose parameters are fitted (all by default); the phases all are.

    Returns
    -------
    (estimates (N, 4), couplings (N,) complex, residual ``mismatch.residual_mismatch``) at the
    best point seen: the start where nothing lowered the residual.

    Where the window holds saturated pixels, the steps are taken on the pixels below saturation
    (the clipped ones have no smooth model) and the residual returned is :meth:`_Joint.residual`,
    the camera's clipped model on the whole window, which the callers compare.
    """
    if joint.camera is not None:
        p, beta_p, _ = _joint_lm_on(joint, start, beta, iterations, move, joint.camera.keep)
        f_start = joint.residual(np.ravel(start), beta=beta)
        f = f_start if np.array_equal(p, start) else joint.residual(p.ravel(), beta=beta_p)
        # a step down on the unclipped pixels can be one up on the clipped ones
        return (p, beta_p, f) if f < f_start else (start, beta, f_start)
    return _joint_lm_on(joint, start, beta, iterations, move, None)


def _joint_lm_on(joint, start, beta, iterations, move, keep):
    """:func:`_joint_lm` on the window's pixels ``keep`` (flat bool mask; None: all of them)."""
    system = joint.system
    modulus = joint.st.observable == "modulus"
    obs = joint.obs.ravel()
    if keep is not None:
        obs = obs[keep]
    total = float(((obs - obs.mean()) ** 2).sum())
    start = np.asarray(start, float)
    n = start.shape[0]
    periods = [_fringe_period(system, d) for d in start[:, 3]]
    lower, upper = _branch_bounds(joint, start, periods)
    steps = _difference_steps(lower, upper, periods)
    beta = np.asarray(beta, complex)
    amp = np.abs(beta)
    move = list(range(n)) if move is None else list(move)

    def field(row):
        f = joint.field(row).ravel()
        f *= np.exp(-1j * piston_phase(system, row[0], row[2]))
        return f if keep is None else f[keep]

    fixed = None if joint.fixed is None else joint.fixed.ravel()
    if keep is not None and fixed is not None:
        fixed = fixed[keep]

    def evaluate(p, psi, fields):
        c = amp * np.exp(1j * psi)
        tot = c @ fields
        if fixed is not None:
            tot += fixed
        sim = abs2(tot)
        if modulus:
            sim = np.sqrt(sim)
        a, b = mismatch.fit_gain_offset(sim[None], obs)
        r = obs - a[0] * sim - b[0]
        return float(r @ r), dict(fields=fields, c=c, tot=tot, sim=sim, a=float(a[0]), r=r)

    p = np.clip(start, lower, upper)
    psi = np.angle(beta)
    rss, cur = evaluate(p, psi, np.array([field(row) for row in p]))
    rss0 = rss
    lam = 1e-3
    for _ in range(int(iterations)):
        conj_tot = np.conj(cur["tot"])
        scale = 0.5 / np.maximum(cur["sim"], 1e-12) if modulus else 1.0
        cols = []
        for k in move:
            # the 8 central-difference neighbours of particle k in one batched render
            shifted = p[k] + np.concatenate([np.diag(steps[k]), -np.diag(steps[k])])
            each = joint.fields(shifted).reshape(8, -1)
            if keep is not None:
                each = each[:, keep]
            each *= np.exp(-1j * piston_phase(system, shifted[:, 0], shifted[:, 2]))[:, None]
            for j in range(4):
                dfield = (each[j] - each[4 + j]) / (2 * steps[k, j])
                cols.append(2 * (conj_tot * cur["c"][k] * dfield).real * scale)
        for k in range(n):
            cols.append(2 * (conj_tot * 1j * cur["c"][k] * cur["fields"][k]).real * scale)
        jac = np.column_stack([cur["a"] * np.array(cols).T, cur["sim"], np.ones(obs.size)])
        norm = np.linalg.norm(jac, axis=0)
        norm[norm == 0] = 1.0
        jn = jac / norm
        g = jn.T @ cur["r"]
        h = jn.T @ jn
        improved = False
        while lam < 1e8:
            try:
                delta = np.linalg.solve(h + lam * np.diag(np.diag(h) + 1e-12), g) / norm
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            p_new = p.copy()
            p_new[move] = np.clip(p[move] + delta[:4 * len(move)].reshape(-1, 4), lower[move], upper[move])
            psi_new = psi + delta[4 * len(move):4 * len(move) + n]
            # only the particles that move need rendering again
            fields = cur["fields"].copy()
            for k in move:
                fields[k] = field(p_new[k])
            rss_new, new = evaluate(p_new, psi_new, fields)
            if rss_new < rss:
                gain = (rss - rss_new) / max(rss, 1e-300)
                p, psi, rss, cur = p_new, psi_new, rss_new, new
                lam = max(lam / 3, 1e-9)
                improved = True
                break
            lam *= 4
        if not improved or gain < 1e-9:
            break
    if rss >= rss0:
        return start, beta, rss0 / total if total else 1.0
    return p, amp * np.exp(1j * psi), rss / total if total else 1.0


def _valley_z(system, z, d, d_new, lo, hi):
    """The z (m) in [lo, hi] where ``d_new`` keeps the fringe frequency of (z, d): d ~ |B_tot(z)|."""
    b0 = abs(float(system.b_tot(z)))
    h = 1e-6
    slope = (abs(float(system.b_tot(z + h))) - abs(float(system.b_tot(z - h)))) / (2 * h)
    if slope == 0 or b0 == 0:
        return z
    return float(np.clip(z + b0 * (d_new / d - 1) / slope, lo, hi))


def _joint_branches(joint, start, beta, hops=3, rounds=2):
    """Joint Levenberg-Marquardt fit of a cluster, then each particle's neighbouring fringe branches.

    One-at-a-time sweeps pick a particle's branch (d +- k periods, z along the valley of constant
    fringe frequency) with its neighbours where they then were; with the neighbours refined
    together (:func:`_joint_lm`) the choice is made again: each particle in turn tries the next
    branch on each side, its own and its overlapping neighbours' parameters refitted (a neighbour
    may have leant towards the wrong branch), walking on while that lowers the residual of the
    cluster's window, up to ``hops`` branches; the round repeats, up to ``rounds`` times, while a
    branch changed.

    Returns (estimates (N, 4), couplings (N,), residual).
    """
    system = joint.system
    p, beta, f = _joint_lm(joint, start, beta)
    for _ in range(int(rounds)):
        changed = False
        for k in range(p.shape[0]):
            per = _fringe_period(system, p[k, 3])
            if not per:
                continue
            for sgn in (-1.0, 1.0):
                for _ in range(int(hops)):
                    d_new = p[k, 3] + sgn * per
                    if not joint.lower[k, 3] <= d_new <= joint.upper[k, 3]:
                        break
                    q = p.copy()
                    q[k, 2] = _valley_z(system, p[k, 2], p[k, 3], d_new, joint.lower[k, 2], joint.upper[k, 2])
                    q[k, 3] = d_new
                    q, b_q, f_q = _joint_lm(joint, q, beta, iterations=3, move=joint.neighbours[k])
                    if not f_q < f:
                        break
                    p, beta, f, changed = q, b_q, f_q, True
        if not changed:
            break
        p, beta, f = _joint_lm(joint, p, beta)
    return p, beta, f


#: Central-difference step of a coupling's phase (rad) and log-amplitude in :func:`_joint_spread`:
#: the image is smooth in both on the scale of 1.
_NUISANCE_STEP = 1e-3


def _joint_spread(joint, est):
    """Standard deviations (N, 4) of the cluster's (x, y, z, d) from the joint Gauss-Newton curvature.

    As for one particle (``fit._fisher_covariance``), but over all 4N parameters of the cluster's
    window with one gain and offset: a particle's marginal variance then includes its
    correlation with its neighbours' parameters, which the one-at-a-time fit holds fixed. The
    couplings' phases (and amplitudes, where ``free_amplitude``) are parameters too, as in the
    fits, which refit them at every evaluation: held, they would credit the cross-interference
    fringes between overlapping PIs, which move with x and z, with position information that a
    free phase takes back. Only relative phases are seen without a held field: the first
    particle's phase is held then.
    """
    n = est.shape[0]
    steps = _difference_steps(joint.lower, joint.upper, [_fringe_period(joint.system, d) for d in est[:, 3]])
    base = [joint.field(row) for row in est]
    beta = np.asarray(joint.beta, complex)
    phases = list(range(0 if joint.fixed is not None else 1, n))
    amps = list(range(n)) if joint.st.free_amplitude else []
    log_amp, psi = np.log(np.abs(beta)), np.angle(beta)

    def image(q):
        # a difference moves one particle or one coupling: the others' fields are the ones at est
        rows = np.reshape(q[:4 * n], (-1, 4))
        a, ph = log_amp.copy(), psi.copy()
        ph[phases] = q[4 * n:4 * n + len(phases)]
        a[amps] = q[4 * n + len(phases):]
        fields = [b if np.array_equal(r, e) else joint.field(r) for r, e, b in zip(rows, est, base)]
        return joint.image(rows, fields, beta=np.exp(a + 1j * ph))

    q = np.r_[est.ravel(), psi[phases], log_amp[amps]]
    dq = np.r_[steps.ravel(), np.full(len(phases) + len(amps), _NUISANCE_STEP)]
    cov = _gauss_newton_covariance(image, q, dq, joint.obs, joint.residual(est.ravel()))
    return np.sqrt(np.abs(np.diag(cov)))[:4 * n].reshape(n, 4)


def _problem_among(img, system, boxes, i, others, est, coupling, st, u):
    """Particle i's problem on its snippet window, the particles ``others`` in its background at
    their estimates ``est[j]`` and couplings ``coupling[j]`` (no background where none)."""
    window = snippet_window(img.shape, boxes[i], u)
    bg = None
    if others:
        sel = np.array([est[j] for j in others])
        bg = _background(system, img.shape, window, Particles(sel[:, 0], sel[:, 1], sel[:, 2], sel[:, 3]), st,
                         [coupling[j] for j in others])
    return _Problem(img, system, boxes[i], u, st, background=bg, window=window)


#: Statuses after which a particle's diameter basins are screened again where its fit ended.
_DOUBTFUL = ("at_bound", "poor_fit")

#: Chi-square excess (standard deviations of the chi-square of a snippet's pixels) above which a
#: clustered particle's fit does not explain its snippet at the frame's pixel noise, and it is
#: searched again from its box with its neighbours in place. A restart is kept only where the
#: cluster's residual drops, so a false alarm costs time, not accuracy: at noise 0.001 on the
#: ten table-2 frames, 2 fixed 3 outliers that 5 left and made none (3 fixed one of them;
#: docs/dense_frames.md, bench/results/table2_low_noise_cluster_workers_restart_sigma2.md).
RESTART_SIGMA = 2.0

#: The frame's model explains its typical particle where the median chi-square excess of the
#: fitted particles is below this; restarts run only then (:func:`_typical_explained`).
EXCESS_SIGMA = 5.0

#: Rounds of restarts over a cluster's unexplained particles before the joint check.
_RESTART_ROUNDS = 2

#: Fewest pixel pairs outside every PI for the frame's noise estimate (below: no estimate).
_NOISE_PAIRS = 1000


def frame_noise_var(image, boxes, margin_px=_RING_MARGIN_PX):
    """Pixel noise variance of a frame, from the pixels no particle image reaches.

    Robust (MAD) variance of the differences of horizontally neighbouring pixels, over pairs
    outside every box disc grown to 0.75 diameters plus ``margin_px`` (a bubble's weaker glare
    disc lies beside the box's), halved; at least the grey-level quantisation's step^2 / 12.
    Differences remove a slowly varying background, the MAD the odd stray PI (the estimate of
    :mod:`ipicl.detect`, there over the whole frame).

    Parameters
    ----------
    image : ndarray of shape (M, N)
        Frame (any intensity units).
    boxes : sequence of Box
        The frame's detections (pixels).
    margin_px : float
        Extra growth of each disc (pixels).

    Returns
    -------
    float or None
        Variance (intensity units squared); None where fewer than 1000 pixel pairs are free of
        particle images, or the estimate is 0.

    Examples
    --------
    >>> import numpy as np, ipicl
    >>> img = 0.1 + 0.03 * np.random.default_rng(1).standard_normal((200, 200))
    >>> round(frame_noise_var(img, [ipicl.Box(100.0, 100.0, 40.0)]) / 0.03 ** 2, 1)
    1.0
    """
    img = _check_image(image)
    rows, cols = img.shape
    free = np.ones(img.shape, bool)
    r = np.arange(rows, dtype=np.float64)[:, None]
    c = np.arange(cols, dtype=np.float64)[None, :]
    for b in boxes:
        rad = 0.75 * b.d_px + margin_px
        r0, r1 = max(0, int(np.floor(b.y_px - rad))), min(rows, int(np.ceil(b.y_px + rad)) + 1)
        c0, c1 = max(0, int(np.floor(b.x_px - rad))), min(cols, int(np.ceil(b.x_px + rad)) + 1)
        if r1 > r0 and c1 > c0:
            free[r0:r1, c0:c1] &= (r[r0:r1] - b.y_px) ** 2 + (c[:, c0:c1] - b.x_px) ** 2 > rad ** 2
    pairs = free[:, 1:] & free[:, :-1]
    if int(pairs.sum()) < _NOISE_PAIRS:
        return None
    var = max(difference_noise(img, pairs) ** 2, quantisation_step(img) ** 2 / 12.0)
    return var if var > 0 else None


def _excess(img, box, u, residual, noise_var):
    """Chi-square excess, in its standard deviations, of a snippet's ``residual_mismatch`` over
    pixel noise of variance ``noise_var``: about 0 for a fit that explains its snippet, large for
    one that does not (-inf for no residual, a failed fit's)."""
    if residual is None:
        return -np.inf
    r0, c0, nr, nc = snippet_window(img.shape, box, u)
    obs = img[r0:r0 + nr, c0:c0 + nc]
    dof = max(obs.size - 6, 1)
    chi2 = residual * float(((obs - obs.mean()) ** 2).sum()) / noise_var
    return (chi2 - dof) / np.sqrt(2.0 * dof)


def _fit_cluster(img, system, boxes, cluster, st, u, sweeps, joint_max):
    """The sweeps and the joint polish of one overlap cluster.

    Returns ``{i: (fit, estimate, coupling)}`` for the particles of ``cluster`` (estimate None
    where the particle could not be set up) and the cluster's wall time.
    """
    tc = time.perf_counter()
    fits, est = {}, {}
    # amplitude and phase of each particle's field in place of its piston (fit.piston_phase):
    # fitted, not computed
    coupling = dict.fromkeys(cluster, 1.0 + 0j)
    order = sorted(cluster, key=lambda i: -_brightness(img, boxes[i]))

    def problem(i):
        return _problem_among(img, system, boxes, i, [j for j in cluster if j != i and est.get(j) is not None],
                              est, coupling, st, u)

    # particles whose last re-screen moved them to another diameter basin
    moved = set()
    basin = (st.d_range[1] - st.d_range[0]) / max(st.grid_steps - 1, 1)
    # a lone particle's problem does not change from sweep to sweep: one is enough
    for sweep in range(int(sweeps) if len(cluster) > 1 else 1):
        for i in order:
            ti = time.perf_counter()
            try:
                prob = problem(i)
            except ValueError as exc:
                fits[i] = ParticleFit(np.nan, np.nan, np.nan, np.nan, "failed", dict.fromkeys("xyzd", np.nan),
                                      {}, 0, time.perf_counter() - ti, {}, f"ValueError: {exc}")
                continue
            start = est.get(i) if sweep > 0 else None
            # later sweeps refine from the previous estimate; the second also screens the
            # global diameter search's basins under the now complete background, and a later
            # one again where that moved the particle to another basin: the basins were
            # screened at the old place, and the place moves with d
            again = sweep == 1 or i in moved
            fit = _solve(prob, st, ti, start=start, refine_only=start is not None, rescreen=again)
            if again and fit.status != "failed":
                (moved.add if abs(fit.d - start[3]) > basin else moved.discard)(i)
            if fit.status != "failed" or fits.get(i) is None:
                fits[i] = fit
                est[i] = np.array([fit.x, fit.y, fit.z, fit.d])
                if fit.status != "failed":
                    coupling[i] = prob.coupling(est[i])
    def rescreened(i):
        """Particle i refitted from its estimate with its diameter basins screened again there,
        the others in place (evaluations and time carried on from its fit)."""
        prob = problem(i)
        prob.evals = fits[i].evaluations
        fit = _solve(prob, st, time.perf_counter() - fits[i].seconds, start=est[i], refine_only=True, rescreen=True)
        return prob, fit

    live = [i for i in cluster if est.get(i) is not None and fits[i].status != "failed"]
    if st.polish and len(cluster) == 1 and live and fits[live[0]].status in _DOUBTFUL:
        # a lone particle on a bound is often in a wrong diameter basin (x then runs to its bound
        # to follow the glare points' offset, which grows with d): keep the re-screen if it
        # explains the snippet better
        (i,) = live
        _, fit = rescreened(i)
        if fit.status != "failed" and fit.mismatch["residual"] < fits[i].mismatch["residual"]:
            fits[i], est[i] = fit, np.array([fit.x, fit.y, fit.z, fit.d])
    if st.polish and 2 <= len(live) <= joint_max:
        tj = time.perf_counter()
        joint = _Joint(img, system, boxes, live, coupling, st, u)
        start = np.array([est[i] for i in live], dtype=float)
        f_start = joint.residual(start.ravel())
        polished, beta, f_joint = _joint_branches(joint, start, joint.beta)

        def adopt(values, betas, t_start):
            _adopt(problem, st, live, est, fits, coupling, values, betas, t_start)

        if f_joint < f_start:
            adopt(polished, beta, tj)
        # a particle the joint fit leaves doubtful may sit in a wrong diameter basin, chosen in the
        # sweeps while its neighbours were still off: its basins are screened again with them in
        # place, and the result kept where the cluster's residual drops. A low_signal one too:
        # in a wrong basin under overlapping PIs a particle explains little of its snippet
        # (table 2, frame 700: a 42.8 um bubble almost covered by two others, sized 66 um, its
        # residual 0.92 against the truth's 0.77)
        doubtful = [i for i in live if fits[i].status in _DOUBTFUL + ("low_signal",)]
        if doubtful:
            _keep_if_lower(joint, live, est, fits, coupling, adopt, rescreened, doubtful)
        _joint_uncertainty(joint, live, est, fits, coupling)
    return {i: (fits[i], est.get(i), coupling[i]) for i in cluster}, time.perf_counter() - tc


def _adopt(problem, st, live, est, fits, coupling, values, betas, t_start):
    """Take a joint fit's estimates and couplings, and each particle's mismatches and status at
    them with the others in place (``problem(i)``). Updates ``est``, ``fits``, ``coupling``."""
    for k, i in enumerate(live):
        est[i], coupling[i] = values[k], betas[k]
    for i in live:
        old = fits[i]
        prob = problem(i)
        prob.evals = old.evaluations
        fits[i] = _finish(prob, st, t_start - old.seconds, old.initial, est[i], old.uncertainty)
        coupling[i] = prob.coupling(est[i])


def _keep_if_lower(joint, live, est, fits, coupling, adopt, refit, members, rounds=1):
    """Refit ``members`` in turn (``refit(i)`` -> (problem, fit)), for up to ``rounds`` rounds
    while any diameter moves; then one joint LM fit from the moved estimates, kept (``adopt``)
    where the cluster's residual drops, everything restored otherwise."""
    tr = time.perf_counter()
    saved = [dict(est), dict(fits), dict(coupling)]
    joint.beta = [coupling[i] for i in live]
    f_before = joint.residual(np.array([est[i] for i in live]).ravel())
    moved = False
    for _ in range(rounds):
        moved_now = False
        for i in members:
            prob, fit = refit(i)
            if fit.status != "failed" and abs(fit.d - est[i][3]) > 1e-6:
                est[i], fits[i], moved_now = np.array([fit.x, fit.y, fit.z, fit.d]), fit, True
                coupling[i] = prob.coupling(est[i])
        moved = moved or moved_now
        if not moved_now:
            break
    if not moved:
        return
    # the refitted particles chose their branch in their own refit: no hops here
    joint.beta = [coupling[i] for i in live]
    polished, beta, f_after = _joint_lm(joint, np.array([est[i] for i in live]), joint.beta)
    if f_after < f_before:
        adopt(polished, beta, tr)
    else:
        for kept, now in zip(saved, (est, fits, coupling)):
            now.update(kept)


def _joint_uncertainty(joint, live, est, fits, coupling):
    """Widen each particle's uncertainty to its joint Gauss-Newton spread (``_joint_spread``)."""
    # the couplings were refitted at the joint result
    joint.beta = [coupling[i] for i in live]
    try:
        spread = _joint_spread(joint, np.array([est[i] for i in live], dtype=float))
    except np.linalg.LinAlgError:
        return
    for k, (i, row) in enumerate(zip(live, spread)):
        # the larger of the two: the one-at-a-time estimate carries the fringe-branch spread
        fits[i].uncertainty = _within_bounds({q: float(np.fmax(fits[i].uncertainty.get(q, np.nan), v))
                                              for q, v in zip("xyzd", row)}, joint.lower[k], joint.upper[k])


def _to_restart(live, fits, excess, restart_sigma):
    """The particles of ``live`` to search again from their boxes: those whose snippet the
    cluster's model leaves unexplained (chi-square ``excess`` above ``restart_sigma``), and
    those that ended ``at_bound`` with x on its bound.

    Why x: a particle in a wrong diameter basin drags x to its bound to follow the glare
    points' offset from the centre, which grows with d. Its excess can stay small where its PI
    is a small share of the snippet or its neighbours take up the misfit (table 2, frame 750 at
    +-1 px: a 121 um bubble overlapping a 196 um one, sized 95 um with x on its bound, excess
    1.4; restarted, 0.4 um off). A bound in y or z alone says less: of the ten table-2 frames'
    particles at +-1 px, 5 of the 17 with x on its bound were d outliers, 1 of the 26 with only
    y or z on theirs (docs/dense_frames.md).
    """
    return [i for i in live if excess[i] > restart_sigma or (fits[i].status == "at_bound" and "x" in fits[i].on_bound)]


def _restart_settings(st):
    """Settings of a search again from the box of a particle the model leaves unexplained: the
    wide-box searches on (``wide_box_search="auto"`` whatever the box uncertainty), since the
    first search from this box already ended in a wrong basin."""
    return replace(st, wide_box_search=True) if st.wide_box_search == "auto" else st


def _restart_cluster(img, system, boxes, cluster, fits, est, coupling, st, u, poor, joint_max=None):
    """Search again from its box each particle ``poor`` of a jointly polished cluster (those of
    :func:`_to_restart`: unexplained, or with x on its bound), the others in place; kept where
    the cluster's joint residual drops.

    ``fits``, ``est``, ``coupling``: the cluster's particles' results (dicts by particle).
    The sweeps' first, from-the-box search of a particle ran with only the brighter ones in
    the model, and the later ones refine from its estimate. Where PIs of similar brightness
    overlap, a particle can settle in a wrong basin that the refinements keep (table 2, frame
    750 at +-5 px: a 211 um bubble of a cluster of five sized 81 um, every status ``ok``; from
    its box with its neighbours in place it is found within 2 um). A second round follows where
    the first moved any: its restarts ran with the later ones still wrong (frame 700 at +-5 px,
    a cluster of three mutually wrong bubbles: found after two rounds, not one).

    A cluster of more than ``joint_max`` particles (no joint polish: its cost grows with the
    square of the size) is restarted a poor particle at a time, the judge being its group: it
    and the particles whose box discs touch its own, the nearest first, up to
    ``joint_max``, fitted jointly with the rest of the cluster held as a fixed field.

    Returns ``{i: (fit, estimate, coupling)}`` and the wall time, as :func:`_fit_cluster`.
    """
    tc = time.perf_counter()
    fits, est, coupling = dict(fits), dict(est), dict(coupling)
    live = [i for i in cluster if est.get(i) is not None and fits[i].status != "failed"]

    def problem(i):
        return _problem_among(img, system, boxes, i, [j for j in cluster if j != i and est.get(j) is not None],
                              est, coupling, st, u)

    st_wide = _restart_settings(st)

    def restarted(i):
        prob = problem(i)
        prob.evals = fits[i].evaluations
        return prob, _solve(prob, st_wide, time.perf_counter() - fits[i].seconds)

    if joint_max is None or len(live) <= joint_max:
        groups = [(live, poor)]
    else:
        groups = [(_group_of(boxes, i, live, u, joint_max), [i]) for i in poor]
    for members, restart in groups:
        held = [j for j in live if j not in members]

        def adopt(values, betas, t_start, members=members):
            _adopt(problem, st, members, est, fits, coupling, values, betas, t_start)

        joint = _Joint(img, system, boxes, members, coupling, st, u, held=[(est[j], coupling[j]) for j in held])
        _keep_if_lower(joint, members, est, fits, coupling, adopt, restarted, restart, rounds=_RESTART_ROUNDS)
        if not held:
            _joint_uncertainty(joint, members, est, fits, coupling)
    return {i: (fits[i], est.get(i), coupling[i]) for i in cluster}, time.perf_counter() - tc


def _group_of(boxes, i, live, u, size):
    """Particle i and the particles of ``live`` whose box discs (grown as for the clustering)
    touch its own, the nearest first, at most ``size`` in all."""
    others = [j for j in live if j != i]
    touch = _touching([boxes[i]] + [boxes[j] for j in others], u + _RING_MARGIN_PX)[0, 1:]
    near = [j for j, t in zip(others, touch) if t]
    near.sort(key=lambda j: np.hypot(boxes[j].x_px - boxes[i].x_px, boxes[j].y_px - boxes[i].y_px))
    return [i] + near[:size - 1]


def _intruders(shape, boxes, clusters, u, margin_px):
    """For each particle, the particles of other clusters whose box disc, grown by ``margin_px``,
    reaches into its snippet window: {i: [j, ...]}, only the particles that have any."""
    label = np.empty(len(boxes), int)
    for k, c in enumerate(clusters):
        label[c] = k
    xy = np.array([[b.x_px, b.y_px] for b in boxes], float)
    reach = np.array([0.5 * b.d_px + margin_px for b in boxes])
    out = {}
    for i, b in enumerate(boxes):
        r0, c0, nr, nc = snippet_window(shape, b, u)
        # the nearest point of the window's pixel area to each disc centre
        dc = np.clip(xy[:, 0], c0 - 0.5, c0 + nc - 0.5) - xy[:, 0]
        dr = np.clip(xy[:, 1], r0 - 0.5, r0 + nr - 0.5) - xy[:, 1]
        hits = np.nonzero((np.hypot(dc, dr) < reach) & (label != label[i]))[0]
        if hits.size:
            out[i] = [int(j) for j in hits]
    return out


def _boundary_pass(img, boxes, clusters, fits, est, coupling, intruders, submit, workers=1):
    """Refit each particle whose window holds part of another cluster's PI, that PI in the model.

    Clusters are those of touching PI discs, but a particle's snippet is a square around its
    disc (plus the box uncertainty), and its corners can hold the rim of a PI of another
    cluster. Solved apart, that PI is unexplained signal in the snippet: a dim particle was
    sized from it (table 2, frame 760: a 22.7 um bubble whose window held the edge of a bright
    PI sized 132 um, its significance 0). Each such particle is refitted
    (:func:`_boundary_refit`) in turn, by particle index, with its cluster and those PIs at
    their estimates in its background.

    ``intruders``: :func:`_intruders` of the frame. ``submit(i, others, est, coupling, fit)`` starts the refit of particle i (the estimates and
    couplings of ``others`` by particle, and its fit) and returns a future of its result; up to
    ``workers`` run at once. A refit waits only for the earlier ones that it or they hold in
    the background, so the result is that of refitting one at a time. Updates ``fits``, ``est``
    and ``coupling`` in place.
    """
    label = {i: k for k, c in enumerate(clusters) for i in c}
    near = {i: [j for j in clusters[label[i]] + extra if j != i]
            for i, extra in intruders.items()}
    order = list(near)
    waits = {j: {i for i in order[:n] if i in near[j] or j in near[i]} for n, j in enumerate(order)}
    done, running = set(), {}
    while order or running:
        for j in [j for j in order if waits[j] <= done][:max(workers - len(running), 0)]:
            order.remove(j)
            if est[j] is None or fits[j].status == "failed":
                done.add(j)
                continue
            others = [k for k in near[j] if est[k] is not None and fits[k].status != "failed"]
            running[submit(j, others, {k: est[k] for k in others + [j]}, {k: coupling[k] for k in others},
                           fits[j])] = j
        if not running:
            continue
        for job in concurrent.futures.wait(running, return_when=concurrent.futures.FIRST_COMPLETED)[0]:
            j = running.pop(job)
            done.add(j)
            if job.result() is not None:
                fits[j], est[j], coupling[j] = job.result()


def _boundary_refit(img, system, boxes, i, others, est, coupling, old, st, u, noise_var=None,
                    restart_sigma=RESTART_SIGMA):
    """Particle i refitted from its estimate with ``others`` in its background at their
    estimates, its diameter basins screened again; kept where it explains the snippet better
    than the estimate does under the same model. Either way its mismatches and status are
    those of this model (:func:`_boundary_pass`).

    With the frame's noise variance ``noise_var``, a particle that this model still leaves
    unexplained at the estimate (chi-square excess above ``restart_sigma``) is also searched
    again from its box, and the better of the two refits kept (table 2, frame 760 at +-5 px: a
    250 um bubble beside another cluster's PI, sized 31 um, then 1.1 um off).

    Returns (fit, estimate, coupling), or None where the problem cannot be set up.
    """
    ti = time.perf_counter()
    try:
        prob = _problem_among(img, system, boxes, i, others, est, coupling, st, u)
        f_old = prob.p_residual(est[i])
    except ValueError:
        return None
    prob.evals = old.evaluations
    fit = _solve(prob, st, ti - old.seconds, start=est[i], refine_only=True, rescreen=True)
    if noise_var is not None and _excess(img, boxes[i], u, f_old, noise_var) > restart_sigma:
        again = _solve(prob, _restart_settings(st), ti - old.seconds)
        if again.status != "failed" and (fit.status == "failed"
                                         or again.mismatch["residual"] < fit.mismatch["residual"]):
            fit = again
    if fit.status != "failed" and fit.mismatch["residual"] < f_old:
        new = np.array([fit.x, fit.y, fit.z, fit.d])
    else:
        new = est[i]
        fit = _finish(prob, st, ti - old.seconds, old.initial, new, old.uncertainty)
    return fit, new, prob.coupling(new)


_WORKER = {}


def _init_worker(img, system, boxes, settings, u, sweeps, joint_max):
    _WORKER.update(args=(img, system, boxes), st=FitSettings(**settings), rest=(u, sweeps, joint_max))


def _cluster_task(cluster):
    w = _WORKER
    return _fit_cluster(*w["args"], cluster, w["st"], *w["rest"])


def _boundary_task(i, others, est, coupling, old, noise_var, restart_sigma):
    w = _WORKER
    return _boundary_refit(*w["args"], i, others, est, coupling, old, w["st"], w["rest"][0], noise_var,
                           restart_sigma)


def _run_here(fn, *args):
    """``fn(*args)`` run in this process, as a done future: the one-process path of the schedule."""
    job = concurrent.futures.Future()
    job.set_result(fn(*args))
    return job


def _restart_task(cluster, fits, est, coupling, poor):
    w = _WORKER
    return _restart_cluster(*w["args"], cluster, fits, est, coupling, w["st"], w["rest"][0], poor, w["rest"][2])


def _excesses(img, boxes, u, fits, noise_var):
    """Chi-square excess (:func:`_excess`) of each particle's snippet, (N,); nan where the fit
    failed or has no residual."""
    return np.array([_excess(img, boxes[i], u, f.mismatch["residual"], noise_var)
                     if f.status != "failed" and "residual" in f.mismatch else np.nan for i, f in enumerate(fits)])


def _typical_explained(excess):
    """Whether the frame's model explains its typical particle at the pixel noise: the median of
    the fitted particles' chi-square excesses (N,) below ``EXCESS_SIGMA``.

    Where it does not (real frames: the model's aperture, phases and brightness are not the
    camera's), every clustered particle would be restarted, for nothing: on the fj_ipi frames
    the fits took 50 % longer with the same results (``bench/real_frames.py``).
    """
    values = excess[np.isfinite(excess)]
    return bool(values.size) and float(np.median(values)) < EXCESS_SIGMA


def _explained_already(excess):
    """Whether :func:`_typical_explained` holds at the end whatever the particles not fitted yet
    (nan in ``excess`` (N,)) give: more than half of all N fitted and explained.

    The median of the m <= N finite excesses at the end is below ``EXCESS_SIGMA`` once more
    than m // 2 of them are, and N // 2 + 1 such particles are more than that for any m.
    """
    return int(np.sum(np.isfinite(excess) & (excess < EXCESS_SIGMA))) >= excess.size // 2 + 1


def _model_explains(img, boxes, u, fits, noise_var, judged=None):
    """:func:`_typical_explained` of the fits ``fits`` (N,) of the particles in ``boxes``, of
    those with indices ``judged`` only where given (:func:`_judged`)."""
    excess = _excesses(img, boxes, u, fits, noise_var)
    return _typical_explained(excess if judged is None else excess[judged])


def _judged(intruders, n):
    """Indices of the particles (of ``n``) whose excess decides the restart gate: those whose
    snippet holds no PI of another cluster (not in ``intruders``, :func:`_intruders`), or all
    where every snippet holds one.

    Until the boundary pass puts them in the model, such PIs are unexplained signal in the
    snippet whatever the particle's fit: table 2's droplet frame 720 at +-5 px had a median
    excess of 6 over all 20 particles, four of them at 45-354 from a neighbouring cluster's
    PIs (0-6 after the boundary pass), so no restart ran, and a 114 um droplet sized 40 um
    with status ``ok`` kept its wrong basin.
    """
    clean = np.array([i for i in range(n) if i not in intruders], int)
    return clean if clean.size else np.arange(n)


@one_blas_thread
def fit_frame(image, system, boxes, *, box_uncertainty_px=1.0, sweeps=3, split=True, margin_px=None,
              joint_max=8, workers=1, restarts=True, noise_var=None, restart_sigma=RESTART_SIGMA, **settings):
    """Fit every particle of a frame, overlapping particles together.

    Parameters
    ----------
    image : ndarray of shape (M, N)
        Observed frame.
    system : OpticalSystem
    boxes : sequence of Box
        One detection per particle.
    box_uncertainty_px : float
        Trust interval of each box's centre and diameter (pixels).
    sweeps : int
        Passes over each cluster: the first fits brightest first with the particles fitted so far
        as background; the second refits each particle's final stage (interference image) from
        its previous estimate with all the others in place, the global diameter search's basins
        screened again; later ones run only the final stage. A particle alone in its cluster is
        fitted once.
    split : bool
        Solve overlap clusters independently (False: the whole frame is one cluster). A particle
        whose snippet window holds part of another cluster's PI is then refitted once with that
        PI, at its estimate, in the model.
    margin_px : float, optional
        Growth of each box disc for the clustering; default ``box_uncertainty_px + 4``.
    joint_max : int
        Clusters of 2 to ``joint_max`` particles get a final joint polish of all their
        parameters (0: none). The cost grows with the square of the cluster size. A larger
        cluster's restarts (below) are judged on groups of at most ``joint_max``.
    workers : int
        Local processes the overlap clusters, their restarts and the boundary refits are shared
        out to (1: this process). Each task is independent of the others running beside it, so
        the result is the same, bit for bit: BLAS runs on one thread here as in
        the workers (a multi-threaded BLAS rounds differently, which moves optimiser paths by
        round-off). Each worker is a fresh single-threaded process (about a second to start and
        fill its caches) that opens its own OpenCL context. For a batch of frames,
        running frames in parallel (``ipicl fit``, :func:`ipicl.fit_frames`) keeps more cores busy;
        this is for the wall time of one frame. As with any spawned process pool, a script that
        calls this must keep its main code under ``if __name__ == "__main__":``.
    restarts : bool
        Search a particle again from its box, with the others in place, where the model of its
        cluster leaves its snippet unexplained at the pixel noise (chi-square excess above
        ``restart_sigma`` of its standard deviations) or its fit ended with x on its bound (a
        wrong diameter basin drags x there); kept where the cluster's residual drops
        (in a cluster of more than ``joint_max``: the residual of the particle's group, it and
        its touching neighbours fitted jointly, the rest of the cluster held in place).
        This runs only where the model explains the frame's typical particle (median excess
        below ``EXCESS_SIGMA`` over the particles whose snippet holds no PI of another
        cluster; not the case on real frames, whose optics the model approximates), a solved
        cluster's restarts as soon as that is decided.
    noise_var : float, optional
        Pixel noise variance of ``image`` (intensity units squared) for that test; default:
        estimated from the pixels no box reaches (:func:`frame_noise_var`; no restarts where
        too few are left). An overestimate hides unexplained particles: with PIs the boxes
        miss, pass the camera's own value.
    restart_sigma : float
        Chi-square excess (its standard deviations, >= 0) above which a particle counts as
        unexplained for the restarts. Lower finds more wrong basins for more time: a restart
        is kept only where the cluster's residual drops, so a false alarm costs time only.
    **settings
        Fields of :class:`ipicl.fit.FitSettings`.

    Returns
    -------
    FrameFit
        Particles in the order of ``boxes``; a particle that could not be fitted keeps its box
        estimate with status ``"failed"``.

    Examples
    --------
    >>> import ipicl
    >>> from ipicl import presets, synth
    >>> s = presets.bubble_tank()
    >>> img, truth = synth.dense_frame(s, n=2, shape=(160, 200), seed=4, noise_var=0.0)
    >>> col, row = s.to_pixels(truth.x, truth.y, truth.z, img.shape)
    >>> boxes = [ipicl.Box(c, r, s.d_pi(z) / s.pixel_pitch) for c, r, z in zip(col, row, truth.z)]
    >>> res = ipicl.fit_frame(img, s, boxes, polish=False, ensemble=0)
    >>> len(res.particles), len(res.status)
    (2, 2)
    """
    t0 = time.perf_counter()
    st = FitSettings(**settings)
    _check_system(system, st)
    img = _check_image(image)
    try:
        boxes = list(boxes)
    except TypeError:
        raise ValueError(f"boxes must be a sequence of ipicl.Box, got {boxes!r}") from None
    if not boxes:
        raise ValueError("boxes must hold at least one Box")
    if not all(isinstance(b, Box) for b in boxes):
        raise ValueError("boxes must be ipicl.Box objects (x_px, y_px, d_px), got "
                         f"{type(next(b for b in boxes if not isinstance(b, Box))).__name__}")
    u = _box_uncertainty(box_uncertainty_px, boxes)
    for name, value, low in (("sweeps", sweeps, 1), ("joint_max", joint_max, 0), ("workers", workers, 1)):
        if not _integer(value, low):
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    if not isinstance(split, (bool, np.bool_)):
        raise ValueError(f"split must be True or False, got {split!r}")
    if workers > 1 and st.queue is not None:
        raise ValueError("workers > 1 needs queue=None: an OpenCL queue cannot be sent to other processes "
                         "(each worker opens its own, see PYOPENCL_CTX)")
    margin = u + _RING_MARGIN_PX if margin_px is None else _check_number("margin_px", margin_px, ">= 0", "pixels")
    clusters = overlap_clusters(boxes, margin) if split else [list(range(len(boxes)))]
    workers = min(int(workers), len(clusters))
    if noise_var is not None:
        noise_var = _check_number("noise_var", noise_var, "> 0", "intensity units squared")
    restart_sigma = _check_number("restart_sigma", restart_sigma, ">= 0", "chi-square standard deviations")
    if not isinstance(restarts, (bool, np.bool_)):
        raise ValueError(f"restarts must be True or False, got {restarts!r}")
    if not restarts:
        noise_var = None
    elif noise_var is None:
        noise_var = frame_noise_var(img, boxes, margin)
    fits = [None] * len(boxes)
    est = [None] * len(boxes)
    coupling = np.ones(len(boxes), complex)

    def take(solved):
        for per_particle, _ in solved:
            for i, (fit, e, beta) in per_particle.items():
                fits[i], est[i], coupling[i] = fit, e, beta

    def poor_of(c, excess):
        """The particles of cluster ``c`` to restart (:func:`_to_restart`) where it is jointly
        polished, else []."""
        live = [i for i in c if est[i] is not None and fits[i].status != "failed"]
        poor = _to_restart(live, fits, excess, restart_sigma)
        return poor if st.polish and len(live) >= 2 and joint_max >= 2 else []

    def args(c):
        return c, {i: fits[i] for i in c}, {i: est[i] for i in c}, {i: coupling[i] for i in c}

    with contextlib.ExitStack() as stack:
        # the same tasks here or in the workers, which hold the frame and the settings themselves
        if workers == 1:
            submit = _run_here
            fit_task, restart_task, boundary_task = (functools.partial(f, img, system, boxes) for f in
                                                     (_fit_cluster, _restart_cluster, _boundary_refit))
            fit_args, local_args, restart_tail = (st, u, sweeps, joint_max), (st, u), (joint_max,)
        else:
            pool = stack.enter_context(process_pool(workers, _init_worker,
                                                    (img, system, boxes, settings, u, sweeps, joint_max)))
            submit, fit_task, restart_task, boundary_task = pool.submit, _cluster_task, _restart_task, _boundary_task
            fit_args = local_args = restart_tail = ()
        # A cluster's restarts depend on its own fits only, and the gate on the frame's median
        # excess can be decided before every cluster is solved (_explained_already): the solved
        # clusters' restarts start then, ahead of the clusters not started yet, so the biggest
        # cluster's restarts do not run last and alone. The result is that of restarting
        # after every cluster.
        excess = np.full(len(boxes), np.nan)
        intruders = _intruders(img.shape, boxes, clusters, u, margin)
        judged = _judged(intruders, len(boxes))
        waiting = sorted(range(len(clusters)), key=lambda k: -len(clusters[k]))
        ready, queued, running = [], set(), {}
        solved, restarted = [None] * len(clusters), {}
        explained = False
        while waiting or ready or running:
            while len(running) < workers and (ready or waiting):
                if ready:
                    k, poor = ready.pop(0)
                    job = submit(restart_task, *args(clusters[k]), *local_args, poor, *restart_tail)
                else:
                    k = waiting.pop(0)
                    job = submit(fit_task, clusters[k], *fit_args)
                running[job] = k
            for job in concurrent.futures.wait(running, return_when=concurrent.futures.FIRST_COMPLETED)[0]:
                k = running.pop(job)
                if k in queued:
                    restarted[k] = job.result()
                    take([restarted[k]])
                    continue
                solved[k] = job.result()
                take([solved[k]])
                if noise_var is not None:
                    excess[clusters[k]] = _excesses(img, [boxes[i] for i in clusters[k]], u,
                                                    [fits[i] for i in clusters[k]], noise_var)
            if noise_var is not None and not explained:
                explained = (_explained_already(excess[judged])
                             or all(s is not None for s in solved) and _typical_explained(excess[judged]))
            if explained:
                for k, c in enumerate(clusters):
                    if solved[k] is not None and k not in queued:
                        queued.add(k)
                        poor = poor_of(c, excess)
                        if poor:
                            ready.append((k, poor))
        restarted = [restarted[k] for k in sorted(restarted)]
        timings = {"clusters": [seconds for _, seconds in solved], "restarts": [seconds for _, seconds in restarted]}
        if restarted:
            # the boundary pass's restarts take the same gate, at the fits as they now are
            explained = _model_explains(img, boxes, u, fits, noise_var, judged)
        if not explained:
            noise_var = None
        if split and len(clusters) > 1:
            tb = time.perf_counter()

            def refit(*a):
                return submit(boundary_task, *a, *local_args, noise_var, restart_sigma)

            _boundary_pass(img, boxes, clusters, fits, est, coupling, intruders, refit, workers)
            timings["boundary"] = time.perf_counter() - tb
    xyzd = np.array([[f.x, f.y, f.z, f.d] for f in fits])
    for i, f in enumerate(fits):
        if not np.all(np.isfinite(xyzd[i])):
            # keep the box estimate for a particle that could not even be set up: reported, not dropped
            b = boxes[i]
            try:
                z = system.z_from_d_pi(b.d_px * system.pixel_pitch, side=st.side)
                x, y = system.from_pixels(b.x_px, b.y_px, z, img.shape)
                xyzd[i] = (float(x), float(y), z, float(np.mean(st.d_range)))
            except ValueError:
                # no depth gives that PI diameter: the focal plane's, so that the particle still
                # maps back onto its box's centre
                x, y = system.from_pixels(b.x_px, b.y_px, 0.0, img.shape)
                xyzd[i] = (float(x), float(y), 0.0, float(np.mean(st.d_range)))
            f.status = "failed"
    unc = {k: np.array([f.uncertainty.get(k, np.nan) for f in fits]) for k in "xyzd"}
    parts = Particles(xyzd[:, 0], xyzd[:, 1], xyzd[:, 2], xyzd[:, 3])
    amplitude = np.where([f.status == "failed" for f in fits], np.nan, np.abs(coupling))
    return FrameFit(parts, [f.status for f in fits], unc, fits, clusters, time.perf_counter() - t0, timings, amplitude)
