"""Real-data checks on the fj_ipi droplet frames (no diameter ground truth).

1. Detection on the six frames (``ipicl.detect.detect``, default settings).
2. Inverse problem on a subsample of the detected PIs, run through ``ipicl.pipeline.run_frames``
   (the engine of ``ipicl fit``) in local processes: whole overlap clusters are sampled, so a
   sampled PI is fitted with every PI that overlaps it. Residual quality per PI: R^2 of the
   rendered model (per-PI gain, common background; ``ipicl.plots.model_image``) against the
   frame inside the PI's detected disc, and the SSIM of the fitted interference image.
3. Isolated PIs (cluster size 1): the fringe frequency (cycles per pixel) of the frame measured by
   the FFT+BB estimator (``ipicl.baseline.fft_bb``, full kernel) against the fringe frequency of
   the InvP result, both as the same estimator applied to the rendered fit and as paper eq. 1-2
   evaluated at the fitted (z, d). Frequencies, not diameters: the system's wavelength and pixel
   pitch are assumed, and both methods map frequency to diameter through the same assumptions.
4. Noise consistency (paper fig. 16 protocol): isolated PIs refitted after adding Gaussian noise
   of standard deviation A / SNR (A: the PI's 99th-percentile level above the frame background)
   inside each PI's window, at a few SNR levels; change of d, z and fringe frequency against the
   noise-free fit.

Writes bench/results/real_frames.md and docs/img/real_*.png. Run from the repository root::

    PYTHONPATH=. python bench/real_frames.py            # ~15 min of CPU on 2 cores
    PYTHONPATH=. python bench/real_frames.py --quick    # a smoke run (a few PIs)
"""

import argparse
import datetime
import platform
import resource
import shlex
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ipicl import Box, Particles, render
from ipicl.baseline import fft_bb
from ipicl.detect import detect, fringe_roll
from ipicl.frame import overlap_clusters
from ipicl.frames_io import derotate, derotated_boxes, read_frame
from ipicl.pipeline import run_frames
from ipicl.plots import model_image, write_png
from ipicl.scattering.geometric import fringe_separation
from ipicl.systemfile import load_system
from _host import cpu_name

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "fj_ipi"
SYSTEM_FILE = ROOT / "ipicl" / "data" / "systems" / "fj_ipi.toml"
DEFAULT_OUT = ROOT / "bench" / "results" / "real_frames.md"
#: Box trust interval (pixels): detected centres are within 2.6 px of the labels for 90 % of PIs
#: (bench/results/detection.md).
U_PX = 3.0
#: A PI is fitted with a good residual when the model explains at least this share of the pixel
#: variance inside its detected disc (strict: the model must reproduce the PI pixel by pixel).
GOOD_R2 = 0.5
#: A PI's fringe pattern is reproduced when the fitted image's Fourier magnitude correlates with the
#: observed one at least this well (-P_dia; what sizing depends on).
GOOD_FDIA = 0.8


def cpu_seconds():
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime



def disc_mask(shape, box, window=None):
    r0, c0, nr, nc = window or (0, 0, *shape)
    rr, cc = np.mgrid[r0:r0 + nr, c0:c0 + nc]
    return (rr - box.y_px) ** 2 + (cc - box.x_px) ** 2 <= (0.5 * box.d_px) ** 2


def window_of(shape, box, pad=1.3):
    half = int(np.ceil(0.5 * box.d_px * pad)) + 4
    r0, c0 = max(0, int(box.y_px) - half), max(0, int(box.x_px) - half)
    r1, c1 = min(shape[0], int(box.y_px) + half + 1), min(shape[1], int(box.x_px) + half + 1)
    return r0, c0, r1 - r0, c1 - c0


def r_squared(obs, model, mask):
    o, m = obs[mask], model[mask]
    sst = float(((o - o.mean()) ** 2).sum())
    return 1.0 - float(((o - m) ** 2).sum()) / sst if sst > 0 else float("nan")


def analytic_frequency(system, z, d):
    """Fringe frequency (cycles per pixel) of paper eq. 1-2 at (z, d): the inverse of fft_bb's d(f)."""
    dw = float(fringe_separation(system.relative_index, system.scattering_angle, (0, 1, 2)))
    scale = 2 * system.wavelength / (system.pixel_pitch * dw)
    return d / (scale * abs(float(system.b_tot(z))))


def model_frequency(system, row, shape, box):
    """fft_bb's full-kernel frequency on the noise-free render of the fitted particle, same box."""
    img = render(system, Particles(row["x"], row["y"], row["z"], row["d"]), shape, backend="numpy",
                 window=window_of(shape, box))
    r0, c0 = window_of(shape, box)[:2]
    local = Box(box.x_px - c0, box.y_px - r0, box.d_px)
    return fft_bb(img, system, local).frequencies[3]


def sample_clusters(boxes, rng, n_target, max_cluster):
    """Whole overlap clusters of at most max_cluster PIs, isolated PIs first, until n_target PIs."""
    clusters = overlap_clusters(boxes, U_PX + 4.0)
    small = [c for c in clusters if len(c) <= max_cluster]
    iso = [c for c in small if len(c) == 1]
    multi = [c for c in small if len(c) > 1]
    rng.shuffle(iso)
    rng.shuffle(multi)
    chosen, n = [], 0
    # about two thirds isolated (for the frequency comparison), the rest in overlap clusters
    for group in (iso[: max(1, int(round(2 * n_target / 3)))], multi, iso[max(1, int(round(2 * n_target / 3))):]):
        for c in group:
            if n >= n_target:
                break
            chosen.append(c)
            n += len(c)
    return sorted(i for c in chosen for i in c), len(clusters), len(iso)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--per-frame", type=int, default=16, help="PIs fitted per frame (whole clusters)")
    ap.add_argument("--full-frame", default="000003", help="frame fitted completely (for the picture)")
    ap.add_argument("--noise-pis", type=int, default=12, help="isolated PIs refitted with added noise")
    ap.add_argument("--snr", type=float, nargs="+", default=[8.0, 4.0, 2.0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="smoke run: 2 PIs per frame, 2 noise PIs")
    ap.add_argument("--free-amplitude", action="store_true", help="fit each PI's brightness (FitSettings.free_amplitude)")
    ap.add_argument("--saturation", type=float, default=None,
                    help="camera saturation level in counts (FitSettings.saturation; the frames are 8-bit: 255). "
                         "The turn by the roll keeps the clipped pixels at the level (frames_io.derotate)")
    ap.add_argument("--no-roll", action="store_true",
                    help="fit the frames as recorded (default: each frame turned by its measured fringe roll)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    if args.quick:
        args.per_frame, args.noise_pis, args.full_frame, args.snr = 2, 2, "", args.snr[:2]

    frames = sorted(args.data.glob("*.png"))
    if not frames:
        sys.exit(f"no frames under {args.data}")
    system = load_system(SYSTEM_FILE)
    # the settings of this check: ensemble off (no uncertainties) and one sweep, to fit the budget
    settings = dict(ensemble=0, free_amplitude=args.free_amplitude)
    if args.saturation is not None:
        settings["saturation"] = args.saturation
    sweeps = 1
    rng = np.random.default_rng(args.seed)
    cpu0, wall0 = cpu_seconds(), time.perf_counter()

    # 1. roll and detection ---------------------------------------------------------------------
    scratch = Path(tempfile.mkdtemp(prefix="ipicl-real-"))
    det, images, chosen, det_rows, rolls, inputs = {}, {}, {}, [], {}, []
    for png in frames:
        img = read_frame(png)
        t0 = time.perf_counter()
        rolls[png.stem] = 0.0
        boxes = detect(img)
        if not args.no_roll:
            # the camera is rolled: the fringes are tilted against the model's columns. As in
            # `ipicl fit --roll auto`: detected on the recorded frame, boxes moved with the turn
            rolls[png.stem] = fringe_roll(img, boxes)
            boxes = derotated_boxes(boxes, rolls[png.stem], img.shape, expand=True)
            img = derotate(img, rolls[png.stem], expand=True, saturation=args.saturation)
            png = scratch / f"{png.stem}.npy"
            np.save(png, img)
        inputs.append(png)
        dt = time.perf_counter() - t0
        images[png.stem], det[png.stem] = img, boxes
        if png.stem == args.full_frame:
            idx, n_cl, n_iso = list(range(len(boxes))), len(overlap_clusters(boxes, U_PX + 4.0)), None
            n_iso = sum(len(c) == 1 for c in overlap_clusters(boxes, U_PX + 4.0))
        else:
            idx, n_cl, n_iso = sample_clusters(boxes, rng, args.per_frame, max_cluster=3)
        chosen[png.stem] = idx
        det_rows.append((png.stem, len(boxes), n_cl, n_iso, len(idx), dt))
    cpu_det = cpu_seconds() - cpu0

    # 2. fits through the batch pipeline --------------------------------------------------------
    frames = inputs
    t0 = time.perf_counter()
    run = run_frames(frames, system, boxes=[[det[p.stem][i] for i in chosen[p.stem]] for p in frames],
                     workers=args.workers, out=scratch / "fit", box_uncertainty_px=U_PX, sweeps=sweeps,
                     max_side=900, **settings)
    fit_wall = time.perf_counter() - t0
    cpu_fit = cpu_seconds() - cpu0 - cpu_det
    rows_of = {p.stem: [r for r in run.rows if r["frame"] == p.stem] for p in frames}

    per_frame, pis = [], []
    for p in frames:
        key, img = p.stem, images[p.stem]
        rows = rows_of[key]
        if not rows:
            continue
        parts = Particles([r["x"] for r in rows], [r["y"] for r in rows], [r["z"] for r in rows],
                          [r["d"] for r in rows])
        model = model_image(system, parts, img.shape, img, saturation=args.saturation)
        good = 0
        for r in rows:
            box = Box(r["box_col"], r["box_row"], r["box_d_px"])
            win = window_of(img.shape, box)
            r0, c0, nr, nc = win
            mask = disc_mask(img.shape, box, win)
            r2 = r_squared(img[r0:r0 + nr, c0:c0 + nc], model[r0:r0 + nr, c0:c0 + nc], mask)
            rec = dict(frame=key, row=r, box=box, r2=r2, ssim=-r["mismatch_coherent"], fdia=-r["mismatch_diameter"],
                       good=r["status"] != "failed" and r2 >= GOOD_R2,
                       fringes=r["status"] != "failed" and -r["mismatch_diameter"] >= GOOD_FDIA)
            good += rec["good"]
            pis.append(rec)
        fr = next(f for f in run.frames if f["frame"] == key)
        per_frame.append((key, len(rows), good, fr["seconds"].get("fit", float("nan")),
                          sum(r["status"] == "at_bound" for r in rows),
                          sum(q["fringes"] for q in pis if q["frame"] == key)))

    # 3. fringe frequency on isolated PIs ---------------------------------------------------------
    iso = [q for q in pis if q["row"]["cluster_size"] == 1 and q["row"]["status"] != "failed"]
    for q in iso:
        img, box, r = images[q["frame"]], q["box"], q["row"]
        try:
            q["f_obs"] = fft_bb(img, system, box).frequencies[3]
        except ValueError:
            q["f_obs"] = float("nan")
        q["f_model"] = model_frequency(system, r, img.shape, box)
        q["f_eq"] = analytic_frequency(system, r["z"], r["d"])

    # 4. noise consistency -----------------------------------------------------------------------
    cpu1 = cpu_seconds()
    # the isolated PIs whose fringes the fit reproduces best: a change under noise is then the
    # estimator's, not a jump between two poor minima
    noisy_set = sorted(iso, key=lambda q: -q["fdia"])[: args.noise_pis]
    noise_rows = []
    if noisy_set:
        paths, boxes_lists, meta = [], [], []
        for level, snr in enumerate(args.snr):
            by_frame = {}
            for q in noisy_set:
                by_frame.setdefault(q["frame"], []).append(q)
            for key, qs in by_frame.items():
                img = images[key].copy()
                background = float(np.median(img))
                for q in qs:
                    r0, c0, nr, nc = window_of(img.shape, q["box"])
                    patch = img[r0:r0 + nr, c0:c0 + nc]
                    amp = float(np.percentile(patch[disc_mask(img.shape, q["box"], (r0, c0, nr, nc))], 99)) - background
                    sigma = amp / snr
                    noise_rng = np.random.default_rng([args.seed, level, int(q["box"].x_px), int(q["box"].y_px)])
                    noisy = patch + noise_rng.normal(0.0, sigma, patch.shape)
                    if args.saturation is not None:
                        # a camera clips the noisier frame too; a clipped pixel's true level lies
                        # somewhere above, so it stays clipped
                        noisy = np.where(patch >= args.saturation, args.saturation,
                                         np.minimum(noisy, args.saturation))
                    img[r0:r0 + nr, c0:c0 + nc] = noisy
                    meta.append((snr, key, q))
                path = scratch / f"{key}_snr{snr:g}.npy"
                np.save(path, img)
                paths.append(path)
                boxes_lists.append([q["box"] for q in qs])
        t0 = time.perf_counter()
        noisy = run_frames(paths, system, boxes=boxes_lists, workers=args.workers, box_uncertainty_px=U_PX,
                           sweeps=sweeps, **settings)
        noise_wall = time.perf_counter() - t0
        lookup = {(r["frame"], round(r["box_col"], 6), round(r["box_row"], 6)): r for r in noisy.rows}
        for snr, key, q in meta:
            r = lookup.get((f"{key}_snr{snr:g}", round(q["box"].x_px, 6), round(q["box"].y_px, 6)))
            if r is None:
                continue
            f_eq = analytic_frequency(system, r["z"], r["d"])
            noise_rows.append(dict(snr=snr, dd=r["d"] - q["row"]["d"], dz=r["z"] - q["row"]["z"],
                                   df=(f_eq - q["f_eq"]) / q["f_eq"], status=r["status"]))
    else:
        noise_wall = 0.0
    cpu_noise = cpu_seconds() - cpu1
    cpu_total, wall_total = cpu_seconds() - cpu0, time.perf_counter() - wall0

    # pictures ----------------------------------------------------------------------------------------
    img_dir = ROOT / "docs" / "img"
    pictures = []
    # the docs show the default run's pictures: a variant (another --out) leaves them alone
    shown = args.out.resolve() == DEFAULT_OUT.resolve()
    for key in [k for k in (args.full_frame, "000000") if shown and k and rows_of.get(k)]:
        for kind in ("overlay", "residual"):
            src = scratch / "fit" / "pictures" / f"{key}_{kind}.png"
            if src.is_file():
                dst = img_dir / f"real_{key}_{kind}.png"
                shutil.copyfile(src, dst)
                if dst.stat().st_size > 500_000:
                    from PIL import Image

                    with Image.open(dst) as im:
                        im.thumbnail((int(im.width * 0.7), int(im.height * 0.7)))
                        write_png(dst, np.asarray(im.convert("RGB")))
                pictures.append((key, kind, dst))

    write_report(args, system, det_rows, per_frame, pis, iso, noise_rows, settings, sweeps, pictures, rolls,
                 dict(cpu_det=cpu_det, cpu_fit=cpu_fit, fit_wall=fit_wall, cpu_noise=cpu_noise,
                      noise_wall=noise_wall, cpu_total=cpu_total, wall_total=wall_total, n_noise=len(noisy_set),
                      noise_z_bound=sum("z" in q["row"]["message"].split(" on the bound")[0].split(", ")
                                        for q in noisy_set)))
    shutil.rmtree(scratch, ignore_errors=True)
    print(f"wrote {args.out} ({cpu_total:.0f} s CPU, {wall_total:.0f} s wall)")


def write_report(args, system, det_rows, per_frame, pis, iso, noise_rows, settings, sweeps, pictures, rolls, t):
    q = lambda a, p: float(np.nanpercentile(a, p)) if len(a) else float("nan")  # noqa: E731
    n_fit = len(pis)
    n_good = sum(p["good"] for p in pis)
    statuses = {}
    for p in pis:
        statuses[p["row"]["status"]] = statuses.get(p["row"]["status"], 0) + 1
    r2 = np.array([p["r2"] for p in pis])
    ssim = np.array([p["ssim"] for p in pis])
    fit_secs = np.array([p["row"]["seconds"] for p in pis])
    fdia = np.array([p["fdia"] for p in pis])
    z_med = float(np.median([p["row"]["z"] for p in pis])) if pis else 6e-3
    lines = [
        "# Real-frame checks (fj_ipi droplet frames)",
        "",
        f"- Date: {datetime.datetime.now().isoformat(timespec='seconds')}",
        f"- CPU: {cpu_name()} ({len(__import__('os').sched_getaffinity(0))} cores available); Python "
        f"{platform.python_version()}, numpy {np.__version__}",
        f"- Command: `PYTHONPATH=. python bench/real_frames.py {shlex.join(sys.argv[1:])}`".rstrip("` ") + "` (from the "
        "repository root)",
        "- System: `ipicl/data/systems/fj_ipi.toml` (wavelength and pixel pitch ASSUMED, aperture and "
        "sensor distance chosen to match the recorded PIs' shape: absolute d and z are not "
        "measurements; frequencies are)",
        ("- Roll: none (frames fitted as recorded)" if not any(rolls.values()) else
         "- Roll: each frame turned by its measured fringe roll (`ipicl.detect.fringe_roll`, then "
         "`ipicl.frames_io.derotate`, the detected boxes moved with it; what `ipicl fit --roll auto` does) "
         "before the fits: "
         + ", ".join(f"{k} {np.degrees(v):.2f} deg" for k, v in rolls.items())),
        "- Detection: `detect(image)`, default settings. Fits: `ipicl.pipeline.run_frames` with "
        f"{args.workers} local processes, box uncertainty {U_PX:g} px, sweeps={sweeps}, "
        f"{', '.join(f'{k}={v}' for k, v in settings.items())}, other settings default (polish on, "
        "d range 20-300 um, numpy float64 forward model).",
        f"- Subsample (CPU budget ~15 min): frame {args.full_frame or '-'} completely, in every other frame "
        f"whole overlap clusters of at most 3 PIs drawn at random (seed {args.seed}), about "
        f"{args.per_frame} PIs per frame, two thirds of them isolated.",
        f"- Time: {t['cpu_total']:.0f} s CPU, {t['wall_total']:.0f} s wall in all (detection {t['cpu_det']:.0f} s "
        f"CPU; fits {t['cpu_fit']:.0f} s CPU / {t['fit_wall']:.0f} s wall; noise refits {t['cpu_noise']:.0f} s "
        f"CPU / {t['noise_wall']:.0f} s wall). Fit time per PI (one process): median "
        f"{q(fit_secs, 50):.1f} s, p90 {q(fit_secs, 90):.1f} s.",
        "",
        "## Detection and fits",
        "",
        f"*Good residual*: the fit did not fail and the rendered model (gain per PI, common background) "
        f"explains at least {GOOD_R2:.0%} of the pixel variance inside the PI's detected disc "
        "(R^2 >= 0.5; the rest is camera noise, which the model does not hold, and model error).",
        "",
        f"*Fringes reproduced*: the fit did not fail and the Fourier magnitude of the fitted image "
        f"correlates with the observed one at least {GOOD_FDIA:g} (-P_dia >= {GOOD_FDIA:g}): the fringe "
        "pattern, which sets the size, is matched even where the PI's shape is not.",
        "",
        "| frame | detected | overlap clusters | isolated | fitted | good residual (R^2 >= 0.5) | fringes reproduced "
        "| at_bound | fit wall time (s) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    pf = {k: (n, g, s, b, fr) for k, n, g, s, b, fr in per_frame}
    for key, n_det, n_cl, n_iso, n_sel, _ in det_rows:
        n, g, s, b, fr = pf.get(key, (0, 0, float("nan"), 0, 0))
        lines.append(f"| {key} | {n_det} | {n_cl} | {n_iso} | {n} | {g} ({g / n:.0%}) | {fr} ({fr / n:.0%}) | {b} | "
                     f"{s:.0f} |" if n else f"| {key} | {n_det} | {n_cl} | {n_iso} | 0 | - | - | - | - |")
    n_fr = sum(p["fringes"] for p in pis)
    lines += [
        f"| **all** | {sum(r[1] for r in det_rows)} | | | {n_fit} | **{n_good} ({n_good / max(n_fit, 1):.0%})** | "
        f"**{n_fr} ({n_fr / max(n_fit, 1):.0%})** | {statuses.get('at_bound', 0)} | |",
        "",
        f"Status of the fitted PIs: {', '.join(f'{k} {v}' for k, v in sorted(statuses.items()))}. "
        f"R^2 inside the disc: median {q(r2, 50):.2f} (p10 {q(r2, 10):.2f}, p90 {q(r2, 90):.2f}); "
        f"R^2 >= 0.25 for {np.mean(r2 >= 0.25):.0%}, > 0 for {np.mean(r2 > 0):.0%}; SSIM of the "
        f"fitted interference image on the snippet: median {q(ssim, 50):.2f} (p10 {q(ssim, 10):.2f}, "
        f"p90 {q(ssim, 90):.2f}); -P_dia: median {q(fdia, 50):.2f} (p10 {q(fdia, 10):.2f}, p90 {q(fdia, 90):.2f}). "
        f"Isolated PIs: good {sum(p['good'] for p in pis if p['row']['cluster_size'] == 1)}"
        f" of {sum(p['row']['cluster_size'] == 1 for p in pis)}; in overlap clusters: good "
        f"{sum(p['good'] for p in pis if p['row']['cluster_size'] > 1)} of "
        f"{sum(p['row']['cluster_size'] > 1 for p in pis)}.",
        "",
    ]
    f_obs = np.array([p["f_obs"] for p in iso])
    f_mod = np.array([p["f_model"] for p in iso])
    f_eq = np.array([p["f_eq"] for p in iso])
    ok = np.isfinite(f_obs) & np.isfinite(f_mod)
    rel_m = (f_mod - f_obs)[ok] / f_obs[ok]
    rel_e = (f_eq - f_obs)[ok] / f_obs[ok]
    good_iso = np.array([p["fringes"] for p in iso])[ok]
    on_bound = {k: sum(k in p["row"]["message"].split(" on the bound")[0].split(", ") for p in pis
                       if p["row"]["status"] == "at_bound") for k in "xyzd"}
    lines += [
        f"Parameters on their bound (at_bound PIs): {', '.join(f'{k} {v}' for k, v in on_bound.items())}. "
        f"z is bounded by the box diameter +-{U_PX:g} px (about "
        f"+-{U_PX * 1e6 * float(system.dz_per_pixel(z_med)):.0f} um at the median fitted z, "
        f"{z_med * 1e3:.1f} mm).",
        "",
        "By the detector's score of the PI (clear PIs have a rim seen over at least half their circle):",
        "",
        "| PIs | n | R^2 median | R^2 p90 | good residual | fringes reproduced | ok / at_bound / low_signal |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, clear in (("score >= 0.5", True), ("score < 0.5", False)):
        grp = [p for p in pis if (p["row"]["box_score"] >= 0.5) == clear]
        if not grp:
            continue
        rr = np.array([p["r2"] for p in grp])
        st = [p["row"]["status"] for p in grp]
        lines.append(f"| {name} | {len(grp)} | {q(rr, 50):.2f} | {q(rr, 90):.2f} | {sum(p['good'] for p in grp)} | "
                     f"{sum(p['fringes'] for p in grp)} | {st.count('ok')} / {st.count('at_bound')} / "
                     f"{st.count('low_signal')} |")
    lines += [
        "",
        "Reading: the PIs' geometry is matched (full discs of the right size, the clear PIs fitted "
        "`ok`), their pixels much less: the residual pictures show fringe-scale stripes inside the "
        "bright PIs, where the recorded fringe contrast and phase vary across the disc and the rim is "
        "brighter than the model's (the camera's and the droplet's detail, not modelled), and a dim "
        "PI's pixel variance is mostly camera noise, which bounds its R^2 well below 1 however good "
        "the fit. The fringe frequency, which sets the size, is what the next section compares."
        + ("" if any(rolls.values()) else " Fitted as recorded, the frames' tilted fringes (a camera "
           "roll, see `--roll`) cannot be matched by the model's vertical ones."),
        "",
        "## Fringe frequency: InvP vs FFT+BB on isolated PIs",
        "",
        "FFT+BB: `fft_bb(frame, system, detected box).frequencies[3]` (full kernel, cycles per pixel). "
        "InvP: the same estimator on the noise-free render of the fitted particle with the same box "
        "(*InvP, measured*), and paper eq. 1-2 at the fitted (z, d) (*InvP, eq. 1-2*).",
        "",
        "| PIs | | median rel. diff. | median abs. rel. diff. | p90 abs. rel. diff. | within 2 % | within 5 % |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, rel in (("InvP, measured", rel_m), ("InvP, eq. 1-2", rel_e)):
        for sel_name, sel in (("all isolated", np.ones(rel.size, bool)), ("fringes reproduced", good_iso)):
            r = rel[sel]
            if r.size:
                lines.append(f"| {r.size} {sel_name} | {name} vs FFT+BB | {np.median(r):+.2%} | "
                             f"{np.median(np.abs(r)):.2%} | {np.percentile(np.abs(r), 90):.2%} | "
                             f"{np.mean(np.abs(r) <= 0.02):.0%} | {np.mean(np.abs(r) <= 0.05):.0%} |")
    if ok.any():
        lines += ["", f"Frequencies seen: {np.min(f_obs[ok]):.3f} to {np.max(f_obs[ok]):.3f} cycles/px; "
                  f"correlation InvP (eq. 1-2) vs FFT+BB: {np.corrcoef(f_eq[ok], f_obs[ok])[0, 1]:.3f}."]
    lines += [
        "",
        "## Consistency under added noise (paper fig. 16 protocol)",
        "",
        f"The {t['n_noise']} isolated PIs with the best fringe match (-P_dia), refitted after "
        "adding Gaussian noise of standard deviation A / SNR inside each PI's window (A: the PI's "
        "99th-percentile level above the frame's median); change against the noise-free fit.",
        "",
        f"In the noise-free fit {t['noise_z_bound']} of these {t['n_noise']} PIs have z on its bound; a "
        "bounded z barely moves under noise, so d and the fringe frequency are the informative columns.",
        "",
        "| SNR | PIs | median abs. change of d (um) | p90 (um) | median abs. change of z (um) | median abs. "
        "rel. change of fringe frequency | status ok/at_bound |",
        "|---|---|---|---|---|---|---|",
    ]
    for snr in args.snr:
        rs = [r for r in noise_rows if r["snr"] == snr]
        if not rs:
            continue
        dd = np.abs([r["dd"] for r in rs]) * 1e6
        dz = np.abs([r["dz"] for r in rs]) * 1e6
        df = np.abs([r["df"] for r in rs])
        okc = sum(r["status"] in ("ok", "at_bound") for r in rs)
        lines.append(f"| {snr:g} | {len(rs)} | {np.median(dd):.2f} | {np.percentile(dd, 90):.2f} | "
                     f"{np.median(dz):.0f} | {np.median(df):.2%} | {okc}/{len(rs)} |")
    if pictures:
        lines += ["", "## Pictures", ""]
        for key, kind, path in pictures:
            what = ("fitted PIs (circle: brightest glare-point disc, label d and z under the assumed system; "
                    "green ok, yellow at_bound, magenta poor_fit) over the detected boxes (cyan)"
                    if kind == "overlay" else "observed | rendered model | residual")
            turned = f" (turned by its roll, {np.degrees(rolls[key]):.2f} deg)" if rolls.get(key) else ""
            lines.append(f"![{key} {kind}](../../docs/img/{path.name}) frame {key}{turned}: {what}")
            lines.append("")
    args.out.write_text("\n".join(lines).rstrip() + "\n")


if __name__ == "__main__":
    main()
