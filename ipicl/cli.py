"""The ``ipicl`` command line: one entry point, subcommands.

Run ``ipicl --help`` or ``ipicl SUBCOMMAND --help``.
"""

import argparse
import contextlib
import math
import multiprocessing
import signal
import sys
import threading
import time
from importlib import resources
from pathlib import Path

import numpy as np


from . import _cl, presets
from .io import read_table, save_png

__all__ = ["main"]


def _data_path(name):
    res = resources.files("ipicl") / "data" / name
    return Path(str(res))


def _device_line(queue):
    if queue is None:
        return "numpy float64 reference (IPICL_OPENCL=0)"
    d = queue.device
    return f"{d.name.strip()} on {d.platform.name.strip()} (fp64: {'yes' if _cl.has_fp64(d) else 'no'})"


def _queue_or_none(device):
    if not _cl.opencl_enabled():
        return None
    return _cl.get_queue(None, device)


def cmd_info(args):
    """Print the OpenCL platforms and devices, which one is used and how to choose another."""
    print(f"ipicl {__import__('ipicl').__version__}")
    if not _cl.opencl_enabled():
        print("OpenCL: turned off (IPICL_OPENCL=0); every call uses the numpy float64 reference path")
        return 0
    rows = _cl.describe_devices()
    if not rows:
        print("OpenCL: no device found. Install a driver, or: python -m pip install pocl-binary-distribution")
        return 1
    print("OpenCL devices:")
    for i, platform, name, kind, units, fp64, problem in rows:
        builds = "runs the kernels" if problem is None else f"CANNOT run the kernels: {problem}"
        print(f"  [{i}] {name}  ({kind}, {units} compute units, fp64: {'yes' if fp64 else 'no'}, {builds})  "
              f"platform: {platform}")
    try:
        q = _cl.get_queue(None, args.device)
        print(f"used: {_device_line(q)}")
    except _cl.OpenCLUnavailable as exc:
        print(f"used: none ({exc})")
        return 1
    print("choose another: --device INDEX on any subcommand, or PYOPENCL_CTX='PLATFORM:DEVICE' "
          "(e.g. PYOPENCL_CTX=0:0); IPICL_OPENCL=0 selects the numpy reference path")
    return 0


def cmd_demo(args):
    """Fit a synthetic dense bubble frame end to end against its ground truth; --render: the render demo."""
    if not args.render:
        return _demo_fit(args)
    import ipicl

    table = read_table(_data_path("demo_tracers.csv"), ["x", "y", "z", "amplitude_re", "amplitude_im"])
    scene = ipicl.Tracers(table["x"], table["y"], table["z"], table["amplitude_re"] + 1j * table["amplitude_im"])
    system = presets.bubble_tank()
    shape = (1024, 1280)
    queue = _queue_or_none(args.device)
    backend = "numpy" if queue is None else "opencl"
    ipicl.render(system, scene, shape, precision=args.precision, queue=queue, backend=backend)
    t0 = time.perf_counter()
    img = ipicl.render(system, scene, shape, precision=args.precision, queue=queue, backend=backend)
    seconds = time.perf_counter() - t0
    out = Path(args.out or "ipicl-demo.png")
    out.parent.mkdir(parents=True, exist_ok=True)
    save_png(out, img)
    print(f"device: {_device_line(queue)}")
    precision = args.precision if queue is not None else "float64"
    print(f"rendered {len(scene)} tracers, {shape[1]} x {shape[0]} px, {precision} precision "
          f"in {seconds * 1e3:.1f} ms (second call; the first builds the kernels)")
    print(f"wrote {out.resolve()}")
    print("next: `ipicl demo` runs the inverse problem on a synthetic bubble frame")
    return 0


def _match(boxes, truth_boxes, tol_px):
    """Index of the detection matching each true box within tol_px (centre and diameter), or None."""
    from scipy.optimize import linear_sum_assignment

    if not boxes:
        return [None] * len(truth_boxes)
    cost = np.array([[max(np.hypot(b.x_px - t.x_px, b.y_px - t.y_px), abs(b.d_px - t.d_px)) for b in boxes]
                     for t in truth_boxes])
    rows, cols = linear_sum_assignment(np.where(cost <= tol_px, cost, 1e9))
    found = [None] * len(truth_boxes)
    for r, c in zip(rows, cols):
        if cost[r, c] <= tol_px:
            found[r] = int(c)
    return found


def _demo_fit(args):
    """Synthetic bubble frame: detect, fit, compare with the ground truth, write pictures."""
    import ipicl
    from .detect import detect
    from .plots import model_image, overlay, pi_circles, residual_panels, write_png

    system = presets.bubble_tank()
    z_range = (2e-3, 5e-3)
    u = 2.0
    t0 = time.perf_counter()
    img, truth = ipicl.synth.dense_frame(system, n=args.particles, shape=(256, 320), seed=args.seed,
                                         z_range=z_range, noise_var=args.noise_var, noise_mean=0.05)
    t_synth = time.perf_counter() - t0
    col, row = system.to_pixels(truth.x, truth.y, truth.z, img.shape)
    d_px = np.atleast_1d(system.d_pi(truth.z)) / system.pixel_pitch
    true_boxes = [ipicl.Box(c, r, d) for c, r, d in zip(col, row, d_px)]
    # a detector sees the brightest glare point's disc, w d / 2 from the particle centre
    seen = [ipicl.Box(*map(float, c)) for c in pi_circles(system, truth, img.shape)]
    t0 = time.perf_counter()
    # the fit uses what the frame shows of a PI cut by its edge: keep those detections
    detected = detect(img, system, z_range_m=z_range, edge_tolerance=1.0)
    t_detect = time.perf_counter() - t0
    print(f"synthetic frame: {len(truth)} bubbles, 320 x 256 px, noise variance {args.noise_var:g} "
          f"(bubble_tank preset, seed {args.seed}) in {t_synth:.1f} s")
    settings = dict(polish=not args.fast)
    if detected and not args.true_boxes:
        boxes = detected
        settings["box_reference"] = "brightest"
        found = _match(detected, seen, u)
        print(f"boxes: {len(detected)} detected in {t_detect:.2f} s; {sum(f is not None for f in found)} of "
              f"{len(truth)} bubbles' brightest glare-point discs found within {u:g} px")
    else:
        rng = np.random.default_rng(args.seed)
        boxes = [ipicl.Box(b.x_px + e[0], b.y_px + e[1], b.d_px + e[2])
                 for b, e in zip(true_boxes, rng.uniform(-1, 1, (len(true_boxes), 3)))]
        found = list(range(len(truth)))
        print(f"boxes: the TRUE boxes with uniform +-1 px errors ({'--true-boxes' if args.true_boxes else 'nothing detected'})")
    sweeps = 1 if args.fast else 2
    res = ipicl.fit_frame(img, system, boxes, box_uncertainty_px=u, sweeps=sweeps, workers=args.workers, **settings)
    print(f"fit: {len(boxes)} particles in {res.seconds:.1f} s (sweeps={sweeps}, polish={settings['polish']}, "
          f"{len(res.clusters)} overlap clusters on {min(args.workers, len(res.clusters))} processes)")
    print(f"{'id':>3} {'d true':>8} {'d fit':>8} {'err':>7}   {'z true':>7} {'z fit':>7} {'err':>7}  status")
    print(f"{'':>3} {'(um)':>8} {'(um)':>8} {'(um)':>7}   {'(mm)':>7} {'(mm)':>7} {'(um)':>7}")
    p = res.particles
    d_err, z_err = [], []
    for i in range(len(truth)):
        j = found[i]
        if j is None:
            print(f"{i:3d} {truth.d[i] * 1e6:8.2f} {'':>8} {'':>7}   {truth.z[i] * 1e3:7.3f} {'':>7} {'':>7}  not detected")
            continue
        print(f"{i:3d} {truth.d[i] * 1e6:8.2f} {p.d[j] * 1e6:8.2f} {(p.d[j] - truth.d[i]) * 1e6:+7.2f}   "
              f"{truth.z[i] * 1e3:7.3f} {p.z[j] * 1e3:7.3f} {(p.z[j] - truth.z[i]) * 1e6:+7.1f}  {res.status[j]}")
        if res.status[j] != "failed":
            d_err.append(abs(p.d[j] - truth.d[i]))
            z_err.append(abs(p.z[j] - truth.z[i]))
    extra = sorted(set(range(len(boxes))) - {j for j in found if j is not None})
    for j in extra:
        print(f"  - {'':>8} {p.d[j] * 1e6:8.2f} {'':>7}   {'':>7} {p.z[j] * 1e3:7.3f} {'':>7}  "
              f"{res.status[j]}, no bubble there (false detection)")
    if d_err:
        print(f"median |d error| {np.median(d_err) * 1e6:.2f} um, median |z error| {np.median(z_err) * 1e6:.1f} um "
              f"over the {len(d_err)} fitted bubbles")
    out = Path(args.out or "ipicl-demo-fit.png")
    out.parent.mkdir(parents=True, exist_ok=True)
    fc, fr = system.to_pixels(p.x, p.y, p.z, img.shape)
    labels = [f"{d * 1e6:.0f}um {z * 1e3:.2f}mm" for d, z in zip(p.d, p.z)]
    write_png(out, overlay(img, boxes, pi_circles(system, p, img.shape), labels, res.status,
                           centres=np.c_[fc, fr]))
    resid = out.with_name(out.stem + "_residual.png")
    write_png(resid, residual_panels(img, model_image(system, p, img.shape, img)))
    print(f"wrote {out.resolve()} and {resid.resolve()}")
    return 0


def _system(args):
    from .systemfile import load_system

    if getattr(args, "system", None):
        return load_system(args.system)
    name = getattr(args, "preset", None) or "bubble_tank"
    if name not in presets.__all__:
        raise ValueError(f"--preset must be one of {presets.__all__}, got {name!r}")
    return getattr(presets, name)()


def cmd_system_show(args):
    """Print a system file's (or preset's) parameters and derived numbers."""
    from .optics import aliasing_limit
    from .systemfile import dumps_system

    system = _system(args)
    print(dumps_system(system).rstrip())
    print()
    for label, value, unit in system.describe():
        print(f"{label:>40s}: {value:10.4g} {unit}")
    for z in (1e-3, 4e-3, 8e-3, *system.depths_of_pi_sizes()):
        try:
            print(f"{'aliasing-free up to d at z = %.4g mm' % (z * 1e3):>40s}: {aliasing_limit(system, z=z) * 1e6:10.4g} um")
        except ValueError as exc:
            print(f"{'aliasing limit':>40s}: {exc}")
            break
    return 0


def _write_frame(path, img):
    """A frame for fitting: 16-bit linear TIFF/PNG (scaled to the maximum) or .npy; PNG otherwise gamma'd."""
    path = Path(path)
    suffix = path.suffix.lower()
    top = float(img.max()) if img.size else 0.0
    counts = np.round(65535 * np.clip(img / top, 0, 1)).astype(np.uint16) if top > 0 else \
        np.zeros(img.shape, np.uint16)
    if suffix in (".tif", ".tiff"):
        import tifffile

        tifffile.imwrite(path, counts)
    elif suffix == ".npy":
        np.save(path, img)
    elif suffix == ".png":
        import imageio.v3 as iio

        iio.imwrite(path, counts)
    else:
        raise ValueError(f"--out must end in .tif, .tiff, .png or .npy, got {path.name!r}")


# What ``ipicl render --out`` writes, by ending: a lossy or 8-bit format other than the viewing
# PNG would be mistaken for a frame to fit, so the others are refused before the render.
_RENDER_OUTPUTS = {".png": "8-bit PNG for viewing (gamma 0.5: fit the .npy or a .tif instead)",
                   ".tif": "16-bit linear TIFF", ".tiff": "16-bit linear TIFF",
                   ".npy": "the float64 values"}


def cmd_render(args):
    """Render a frame of particles (CSV with x, y, z, d in metres) to a picture and a .npy array."""
    import ipicl
    from .synth import add_noise

    out = Path(args.out)
    what = _RENDER_OUTPUTS.get(out.suffix.lower())
    if what is None:
        raise ValueError(f"--out must end in {', '.join(_RENDER_OUTPUTS)} (PNG for viewing, TIFF or .npy for "
                         f"fitting), got {out.name!r}")
    table = read_table(args.particles, ["x", "y", "z", "d"])
    system = _system(args)
    shape = tuple(args.shape) if args.shape else system.sensor_shape
    queue = _queue_or_none(args.device)
    img = ipicl.render(system, ipicl.Particles(table["x"], table["y"], table["z"], table["d"]), shape,
                       precision=args.precision, queue=queue, backend="numpy" if queue is None else "opencl")
    if args.noise_var is not None:
        if args.noise_var < 0:
            raise ValueError(f"--noise-var must be >= 0, got {args.noise_var!r}")
        img = add_noise(img, np.random.default_rng(args.seed), mean=args.noise_mean, var=args.noise_var)
    out.parent.mkdir(parents=True, exist_ok=True)
    values = out.with_suffix(".npy")
    if out.suffix.lower() in (".tif", ".tiff"):
        _write_frame(out, img)
    elif out.suffix.lower() == ".png":
        save_png(out, img)
    np.save(values, img)
    noise = "" if args.noise_var is None else f", noise mean {args.noise_mean:g} variance {args.noise_var:g}"
    print(f"rendered {len(table['x'])} particles, {shape[1]} x {shape[0]} px on {_device_line(queue)}{noise}")
    beside = "" if values == out else f" and {values.resolve()} (the float64 values)"
    print(f"wrote {out.resolve()} ({what}){beside}")
    return 0


def cmd_synth(args):
    """Write a synthetic experiment: random bubble/droplet frames with their ground truth and boxes."""
    from .io import write_table
    from .synth import dense_frame, write_truth

    system = _system(args)
    if args.frames < 1 or args.particles < 1:
        raise ValueError("--frames and --particles must be >= 1")
    if args.box_error_px < 0:
        raise ValueError(f"--box-error-px must be >= 0, got {args.box_error_px!r}")
    out = Path(args.out)
    for sub in ("truth", "boxes"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    shape = tuple(args.shape)
    z_range = tuple(np.array(args.z_range_mm) * 1e-3)
    d_range = tuple(np.array(args.d_range_um) * 1e-6)
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    bar = _Progress(args.frames)
    for k in range(args.frames):
        img, truth = dense_frame(system, n=args.particles, shape=shape, seed=args.seed * 100003 + k,
                                 z_range=z_range, d_range=d_range, noise_var=args.noise_var,
                                 overlap=not args.no_overlap)
        name = f"frame_{k:04d}"
        _write_frame(out / f"{name}.{args.format}", img)
        write_truth(out / "truth" / f"{name}.csv", system, truth, img.shape)
        col, row = system.to_pixels(truth.x, truth.y, truth.z, img.shape)
        d_px = np.atleast_1d(system.d_pi(truth.z)) / system.pixel_pitch
        err = rng.uniform(-args.box_error_px, args.box_error_px, (len(truth), 3))
        write_table(out / "boxes" / f"{name}.csv", {"x_px": col + err[:, 0], "y_px": row + err[:, 1],
                                                      "d_px": d_px + err[:, 2]})
        if not args.quiet and args.frames > 1:
            bar.update(k + 1, name)
    if not args.quiet:
        print(f"wrote {args.frames} frames of {args.particles} particles ({shape[1]} x {shape[0]} px) to "
              f"{out.resolve()} in {time.perf_counter() - t0:.1f} s: {args.format} frames, truth/ (x, y, z, d in m; "
              f"col, row, d_px), boxes/ (true boxes, +-{args.box_error_px:g} px errors)")
    return 0


class _Progress:
    """A text progress bar on stderr: redrawn in place on a terminal, one line per step otherwise."""

    def __init__(self, total, stream=None):
        self.total = total
        self.stream = stream or sys.stderr
        self.t0 = time.perf_counter()
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def update(self, done, note=""):
        frac = done / self.total if self.total else 1.0
        width = 30
        bar = "#" * int(round(width * frac)) + "." * (width - int(round(width * frac)))
        elapsed = time.perf_counter() - self.t0
        eta = elapsed / frac - elapsed if frac > 0 else float("nan")
        line = f"[{bar}] {done}/{self.total}  {elapsed:5.0f} s  eta {eta:4.0f} s  {note}"
        if self.tty:
            self.stream.write("\r" + line[:120].ljust(120))
            if done >= self.total:
                self.stream.write("\n")
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


def _parse_set(items):
    """--set KEY=VALUE pairs: values as JSON (numbers, true/false, null, [lists]), Python's
    True/False/None, else strings."""
    import json

    words = {"true": True, "false": False, "none": None}
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            # a Python spelling of a constant is that constant, not the (truthy) text "False"
            out[key.strip()] = words.get(value.strip().lower(), value)
    return out


def cmd_fit(args):
    """Detect and fit every particle of camera frames; write particles.csv, run.json and pictures."""
    from .pipeline import _check_detection, run_frames

    system = _system(args)
    settings = {}
    if args.d_range_um:
        settings["d_range"] = (args.d_range_um[0] * 1e-6, args.d_range_um[1] * 1e-6)
    for name in ("ensemble", "side", "backend", "precision", "observable", "saturation"):
        if getattr(args, name) is not None:
            settings[name] = getattr(args, name)
    if args.no_polish:
        settings["polish"] = False
    if args.free_amplitude:
        settings["free_amplitude"] = True
    settings.update(_parse_set(args.set))
    detection = {}
    if args.z_range_mm:
        detection["z_range_m"] = (args.z_range_mm[0] * 1e-3, args.z_range_mm[1] * 1e-3)
    for name in ("min_radius_px", "max_radius_px", "threshold"):
        if getattr(args, name) is not None:
            detection[name] = getattr(args, name)
    # refused here, in the options' names, rather than by run_frames in the detector's
    _check_detection(detection, system, labels={"z_range_m": "--z-range-mm (z_range_m, m)", "threshold": "--threshold",
                                                "min_radius_px": "--min-radius-px", "max_radius_px": "--max-radius-px"})
    roll = None
    if args.roll is not None:
        if args.roll == "auto":
            roll = "auto"
        else:
            try:
                degrees = float(args.roll)
            except ValueError:
                raise ValueError(f"--roll must be an angle in degrees or 'auto', got {args.roll!r}") from None
            if not -90.0 <= degrees <= 90.0:
                raise ValueError(f"--roll must be in [-90, 90] degrees or 'auto', got {args.roll!r}")
            roll = math.radians(degrees)
    bar = _Progress(0)

    def show_progress(done, total, rec):
        bar.total = total
        if total > 1:
            bar.update(done, f"{rec['frame']}: " + (f"{rec['n_particles']} particles" if rec["status"] == "done"
                                                     else "FAILED"))

    progress = None if args.quiet else show_progress
    if not args.no_pictures:
        from .plots import SMALLEST_SIDE_PX

        if args.picture_size < SMALLEST_SIDE_PX:
            raise ValueError(f"--picture-size must be >= {SMALLEST_SIDE_PX} px (or --no-pictures), "
                             f"got {args.picture_size}")
    out = Path(args.out)
    run = run_frames(args.frames, system, boxes=args.boxes, workers=args.workers, scheduler=args.scheduler,
                     out=out, resume=args.resume, box_uncertainty_px=args.box_uncertainty_px, sweeps=args.sweeps,
                     detection=detection, pictures=not args.no_pictures, max_side=args.picture_size,
                     device=args.device, roll=roll, progress=progress, command=["ipicl", *args.argv], **settings)
    tot = run.info["totals"]
    ok = tot["done"] + tot["skipped"]
    for f in run.failed:
        print(f"ipicl fit: skipped bad frame {f['path']}: {f['reason']}", file=sys.stderr)
    for rec in run.frames:
        if rec["status"] == "skipped":
            continue  # a resumed frame's warnings were reported by the run that fitted it
        for text in rec.get("warnings") or ():
            print(f"ipicl fit: frame {rec['frame']}: {text}", file=sys.stderr)
    if not args.quiet:
        ex = run.info["execution"]
        where = f"Dask scheduler {ex['scheduler']}" if ex["mode"] == "dask" else \
            (f"{ex['workers']} local processes" if ex["mode"] == "processes" else
             f"this process, its clusters shared out to {ex['cluster_workers']} processes"
             if ex.get("cluster_workers", 1) > 1 else "this process")
        per = tot["seconds_per_frame_mean"]
        print(f"frames: {tot['done']} fitted, {tot['skipped']} skipped (finished earlier), {tot['failed']} failed, "
              f"of {tot['frames']}; {run.seconds:.1f} s on {where}"
              + (f", {per:.1f} s per frame" if per else ""))
        by = ", ".join(f"{k} {v}" for k, v in sorted(tot["particles_by_status"].items()))
        print(f"particles: {tot['particles']}" + (f" ({by})" if by else ""))
        for dev in run.info["devices"]:
            print(f"device: {dev}")
        drawn = sum(len(rec.get("pictures", ())) for rec in run.frames if rec["status"] == "done")
        print(f"wrote {out.resolve() / 'particles.csv'}, run.json" + (f", pictures/ ({drawn} PNGs)" if drawn else ""))
    return 0 if ok > 0 else 1


def cmd_sweep_aliasing(args):
    """Sweep z at a fixed d and d at a fixed z across the aliasing limit; FFT+BB vs inverse problem."""
    from .io import write_table
    from .sweeps import aliasing_sweep

    system = _system(args)
    rows = aliasing_sweep(system, d_fixed=args.d_um * 1e-6, z_fixed=args.z_mm * 1e-3,
                          z_values=None if not args.z_mm_values else np.array(args.z_mm_values) * 1e-3,
                          d_values=None if not args.d_um_values else np.array(args.d_um_values) * 1e-6)
    write_table(args.out, {k: [r[k] for r in rows] for k in rows[0]})
    for r in rows:
        print(f"{r['sweep']}  z={r['z'] * 1e3:6.2f} mm  d={r['d'] * 1e6:6.1f} um  "
              f"{'ALIASED' if r['aliased'] else 'ok     '}  FFT+BB {r['err_fft'] * 1e6:+8.2f} um  "
              f"InvP {r['err_invp'] * 1e6:+8.3f} um")
    print(f"wrote {Path(args.out).resolve()}")
    return 0


def _add_system_args(p, required=False):
    g = p.add_mutually_exclusive_group(required=required)
    g.add_argument("--system", metavar="FILE", help="optical system TOML file (format: docs/cli.md; shipped ones: "
                                    "ipicl/data/systems/)")
    g.add_argument("--preset", metavar="NAME", help=f"built-in system: one of {', '.join(presets.__all__)}"
                                    + ("" if required else " (default bubble_tank)"))


_FORMATTER = argparse.RawDescriptionHelpFormatter

_MAIN_EPILOG = """\
start here:
  ipicl info                      which OpenCL devices are found and used
  ipicl demo                      detect and fit a synthetic bubble frame, errors vs its ground truth
  ipicl demo --render             render the bundled 1280 x 1024 example frame (seconds)
  ipicl fit frames/ --system my_setup.toml --out results/
                                  detect and fit every frame of a folder, in parallel
  ipicl SUBCOMMAND --help         options and examples of each subcommand

devices: --device INDEX (see `ipicl info`), PYOPENCL_CTX, or IPICL_OPENCL=0 for numpy.
documentation: docs/cli.md"""

_FIT_EPILOG = """\
examples:
  # a folder of 16-bit TIFF frames, the set-up described in a system file, all cores:
  ipicl fit run42/ --system my_setup.toml --out run42_fit/

  # the fj_ipi droplet frames with their hand-drawn circles as boxes (an external detector):
  ipicl fit ../shared/data/fj_ipi/000000.png --system ipicl/data/systems/fj_ipi.toml \\
      --boxes ../shared/data/fj_ipi/ --box-uncertainty-px 3 --d-range-um 20 200 --roll auto --out fj_fit/

  # a quick look (no polish, one sweep), then the full fit of the same frames, resumable:
  ipicl fit frames/*.tif --preset bubble_tank --out quick/ --no-polish --sweeps 1
  ipicl fit frames/*.tif --preset bubble_tank --out full/ --resume    # rerun after an interruption

  # on a Dask cluster (`dask scheduler` + `dask worker tcp://host:8786 --nthreads 1` on each node):
  ipicl fit /shared/frames/ --system setup.toml --out /shared/fit/ --scheduler tcp://host:8786

outputs (columns: docs/cli.md):
  OUT/particles.csv               one row per particle per frame: frame, id, x, y, z, d (m), col, row,
                                  d_px (pixels), box, status, mismatch values, uncertainties, message
  OUT/run.json                    system (TOML text), settings, versions, devices, timings per frame,
                                  failed frames with reasons
  OUT/pictures/NAME_overlay.png   frame, detection boxes (cyan), fits (circles: d in um, z in mm;
                                  green ok, yellow at_bound, orange low_signal, magenta poor_fit,
                                  blue no_fringes, red failed)
  OUT/pictures/NAME_residual.png  observed | rendered model | residual
  OUT/frames/NAME.csv, .json      per-frame results, written as each frame finishes (--resume)

A bad frame (unreadable, no particle image found, fit error) is reported and skipped; the exit
code is 0 when at least one frame was fitted, else 1."""


class _Terminated(KeyboardInterrupt):
    """SIGTERM (``kill PID``, a batch system's time limit), taken as Ctrl-C is."""


@contextlib.contextmanager
def _terminate_as_interrupt():
    """SIGTERM ends a command as Ctrl-C does: the finished frames are merged into particles.csv
    and run.json, and the worker processes are stopped. Python's default dies at once, leaving
    no run.json and the spawned workers orphaned, idle for ever (they wait on a dead parent)."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be set from the main thread
        return

    def stop(signum, frame):
        # Ctrl-C reaches the workers through the terminal's process group; kill PID does not
        for child in multiprocessing.active_children():
            child.terminate()
        raise _Terminated()

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def build_parser():
    """The ``ipicl`` argument parser (all subcommands)."""
    parser = argparse.ArgumentParser(
        prog="ipicl", formatter_class=_FORMATTER, epilog=_MAIN_EPILOG,
        description="Interferometric particle imaging by an inverse problem: render, fit and inspect IPI/DPTV "
                    "frames.")
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND")

    p = sub.add_parser("info", help="list OpenCL devices and the one in use",
                       description=cmd_info.__doc__)
    p.add_argument("--device", type=int, default=None, help="device index from this list")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("demo", help="fit a synthetic bubble frame end to end; --render: render the example frame",
                       description=cmd_demo.__doc__, formatter_class=_FORMATTER, epilog="""\
examples:
  ipicl demo                      6 bubbles on 320 x 256 px: detect, fit, errors vs ground truth (~1 min)
  ipicl demo --fast               the same without the final polish stage (less accurate, faster)
  ipicl demo --render             render 1280 x 1024 px of dense tracers, print device and time""")
    p.add_argument("--out", default=None,
                   help="output PNG (default ipicl-demo-fit.png and a _residual.png; with --render ipicl-demo.png)")
    p.add_argument("--precision", choices=("single", "double"), default="single",
                   help="OpenCL accumulation precision of the render (default: %(default)s)")
    p.add_argument("--device", type=int, default=None, help="OpenCL device index (see `ipicl info`)")
    p.add_argument("--render", action="store_true", help="render the bundled tracer frame instead of fitting")
    p.add_argument("--particles", type=int, default=6, help="bubbles in the fitted frame (default %(default)s)")
    p.add_argument("--noise-var", type=float, default=0.01,
                   help="noise variance of the fitted frame, in units of its maximum (default %(default)s)")
    p.add_argument("--seed", type=int, default=7, help="seed of the fitted frame (default %(default)s)")
    p.add_argument("--fast", action="store_true", help="fit without polish, one sweep")
    p.add_argument("--true-boxes", action="store_true",
                   help="fit from the true boxes with +-1 px errors instead of the detector's")
    p.add_argument("--workers", type=int, metavar="N", default=1,
                   help="local processes the frame's overlap clusters are shared out to (default 1: this "
                        "frame is too small for the ~1 s a worker needs to start and fill its caches)")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("system", help="optical system files", description="Inspect optical system files.",
                       formatter_class=_FORMATTER, epilog="""\
examples:
  ipicl system show ipicl/data/systems/fj_ipi.toml
  ipicl system show --preset single_lens""")
    ssub = p.add_subparsers(dest="system_command", metavar="ACTION")
    q = ssub.add_parser("show", help="print a system and its derived numbers", description=cmd_system_show.__doc__)
    q.add_argument("file", nargs="?", help="system TOML file (default: --preset)")
    q.add_argument("--preset", help=f"built-in system: one of {', '.join(presets.__all__)}")
    q.set_defaults(func=lambda a: cmd_system_show(argparse.Namespace(system=a.file, preset=a.preset)))

    p = sub.add_parser("render", help="render particles from a CSV to a frame", description=cmd_render.__doc__,
                       formatter_class=_FORMATTER, epilog="""\
examples:
  ipicl render particles.csv --preset bubble_tank --shape 256 320 --out frame.png
  ipicl render particles.csv --system setup.toml --noise-var 0.01 --out frame.tif   # 16-bit, for `ipicl fit`

The CSV holds x, y, z, d in metres (header row). A .png is gamma-encoded for viewing; fit the
.npy written beside it, or write a .tif (linear 16 bit).""")
    p.add_argument("particles", help="CSV with columns x, y, z, d (metres)")
    _add_system_args(p)
    p.add_argument("--out", default="frame.png", help="output .png (8-bit, gamma 0.5: viewing), .tif/.tiff "
                                                      "(16-bit linear: fitting) or .npy (float64 values); a .npy "
                                                      "with the values is written beside a picture")
    p.add_argument("--shape", type=int, nargs=2, metavar=("ROWS", "COLS"), help="frame shape (default: sensor)")
    p.add_argument("--precision", choices=("single", "double"), default="single")
    p.add_argument("--noise-var", type=float, default=None,
                   help="add Gaussian noise of this variance to the frame normalised to max 1, then clip to "
                        "[0, 1] (paper: 0.1); default no noise, no normalisation")
    p.add_argument("--noise-mean", type=float, default=0.1, help="mean of that noise (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default %(default)s)")
    p.add_argument("--device", type=int, default=None, help="OpenCL device index (see `ipicl info`)")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("synth", help="write a synthetic experiment (frames, truth, boxes)",
                       description=cmd_synth.__doc__, formatter_class=_FORMATTER, epilog="""\
examples:
  ipicl synth --frames 50 --particles 4 --out exp50/
  ipicl fit exp50/ --preset bubble_tank --boxes exp50/boxes/ --box-uncertainty-px 1.5 --out exp50_fit/

Writes OUT/frame_NNNN.tif (16-bit linear), OUT/truth/frame_NNNN.csv (x, y, z, d in m; col, row,
d_px in pixels) and OUT/boxes/frame_NNNN.csv (x_px, y_px, d_px: the true boxes with uniform
errors of --box-error-px, standing in for a detector).""")
    _add_system_args(p)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--frames", type=int, default=10, help="number of frames (default %(default)s)")
    p.add_argument("--particles", type=int, default=4, help="particles per frame (default %(default)s)")
    p.add_argument("--shape", type=int, nargs=2, default=(256, 320), metavar=("ROWS", "COLS"),
                   help="frame shape (default %(default)s)")
    p.add_argument("--z-range-mm", type=float, nargs=2, default=(2.0, 5.0), metavar=("ZMIN", "ZMAX"),
                   help="depth range (mm, default %(default)s)")
    p.add_argument("--d-range-um", type=float, nargs=2, default=(20.0, 300.0), metavar=("DMIN", "DMAX"),
                   help="diameter range (um, default %(default)s)")
    p.add_argument("--noise-var", type=float, default=0.01, help="noise variance (default %(default)s)")
    p.add_argument("--no-overlap", action="store_true", help="no overlapping particle images")
    p.add_argument("--box-error-px", type=float, default=1.0, help="box errors (px, default %(default)s)")
    p.add_argument("--format", choices=("tif", "png", "npy"), default="tif", help="frame files (default tif)")
    p.add_argument("--seed", type=int, default=0, help="seed (default %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress or summary")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("fit", help="detect and fit frames: particles.csv, run.json, pictures",
                       description=cmd_fit.__doc__, formatter_class=_FORMATTER, epilog=_FIT_EPILOG)
    p.add_argument("frames", nargs="+", metavar="FRAMES",
                   help="frame files (16-bit TIFF, PNG, BMP, .npy) or folders of them")
    _add_system_args(p, required=True)
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    g = p.add_argument_group("boxes (detection)")
    g.add_argument("--boxes", metavar="CSV_JSON_OR_DIR",
                   help="skip detection: boxes of an external detector, a CSV (x_px, y_px, d_px or radius_px) "
                        "or labelme JSON for every frame, or a folder with NAME.csv / NAME.json per frame")
    g.add_argument("--box-uncertainty-px", type=float, default=1.0, metavar="PX",
                   help="trust interval of each box's centre and diameter (px, default %(default)s; 3-5 for "
                        "hand-drawn or detected boxes of real frames)")
    g.add_argument("--z-range-mm", type=float, nargs=2, metavar=("ZMIN", "ZMAX"),
                   help="depth range: sets the detector's PI radius range from the system's d_PI(z)")
    g.add_argument("--min-radius-px", type=float, metavar="PX", help="smallest PI radius searched (px, default 8)")
    g.add_argument("--max-radius-px", type=float, metavar="PX", help="largest PI radius searched (px, default 64)")
    g.add_argument("--threshold", type=float, metavar="SCORE", help="detector's circle score threshold in [0, 1] (default 0.25)")
    g.add_argument("--roll", metavar="DEG_OR_auto",
                   help="camera roll: turn each frame so its fringes run along the columns, as the model's do; "
                        "an angle (deg, of the direction across the recorded fringes from +x towards +y) or "
                        "'auto' to measure it per frame; boxes are found on the frame as recorded and moved with it "
                        "(the fj_ipi frames need about 7 deg)")
    g = p.add_argument_group("inverse problem")
    g.add_argument("--d-range-um", type=float, nargs=2, metavar=("DMIN", "DMAX"),
                   help="diameter search interval (um, default 20 300)")
    g.add_argument("--sweeps", type=int, default=3, metavar="N", help="passes over each overlap cluster (default %(default)s)")
    g.add_argument("--no-polish", action="store_true", help="skip the final stage (faster, less accurate)")
    g.add_argument("--free-amplitude", action="store_true",
                   help="fit each PI's brightness instead of trusting the scattering model's (laser-sheet "
                        "profile, polarisation, absorption; docs/dense_frames.md)")
    g.add_argument("--saturation", type=float, metavar="COUNTS",
                   help="the camera's saturation level in the frames' counts (e.g. 255 for 8-bit frames, 4095 for a "
                        "12-bit camera): pixels at or above it are taken as clipped, and the model is clipped as the "
                        "camera clips (default: no pixel is taken as clipped; docs/fitting.md)")
    g.add_argument("--ensemble", type=int, metavar="N", help="perturbed restarts of the final stage (default 0); with the default residual polish "
                   "they are extra starts, the uncertainties come from the likelihood")
    g.add_argument("--side", type=int, choices=(1, -1), help="side of focus: 1 beyond the focal plane (default)")
    g.add_argument("--observable", choices=("intensity", "modulus"), help="what the frames hold (default intensity)")
    g.add_argument("--backend", choices=("numpy", "opencl"), help="forward model of the fit (default numpy)")
    g.add_argument("--precision", choices=("single", "double"), help="OpenCL precision (default double)")
    g.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="any other field of ipicl.fit.FitSettings, e.g. --set grid_steps=90 (repeatable)")
    g = p.add_argument_group("execution")
    x = g.add_mutually_exclusive_group()
    x.add_argument("--workers", type=int, metavar="N", help="local processes (default: CPU count; 1: this process)")
    x.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run on a Dask distributed cluster")
    g.add_argument("--resume", action="store_true", help="skip frames already finished in --out")
    g.add_argument("--device", type=int, default=None, metavar="INDEX", help="OpenCL device index (see `ipicl info`)")
    g.add_argument("--no-pictures", action="store_true", help="write no overlay/residual PNGs")
    g.add_argument("--picture-size", type=int, default=1280, metavar="PX", help="longest side of an overlay (px, at least "
                   "64, default %(default)s; the residual sheet is 1.5x wider)")
    g.add_argument("--quiet", action="store_true", help="no progress bar or summary (errors still go to stderr)")
    p.set_defaults(func=cmd_fit)

    p = sub.add_parser("sweep", help="parameter sweeps", description="Parameter sweeps over an optical system.",
                       formatter_class=_FORMATTER, epilog="""\
examples:
  ipicl sweep aliasing --preset bubble_tank --out aliasing.csv
  ipicl sweep aliasing --system setup.toml --d-um 150 --z-mm-values 2 4 6 8""")
    ssub = p.add_subparsers(dest="sweep_command", metavar="SWEEP")
    q = ssub.add_parser("aliasing", help="FFT+BB vs inverse problem across the aliasing limit",
                        description=cmd_sweep_aliasing.__doc__)
    _add_system_args(q)
    q.add_argument("--d-um", type=float, default=100.0, help="diameter of the z sweep (um, default %(default)s)")
    q.add_argument("--z-mm", type=float, default=7.0, help="depth of the d sweep (mm, default %(default)s)")
    q.add_argument("--z-mm-values", type=float, nargs="+", help="depths of the z sweep (mm)")
    q.add_argument("--d-um-values", type=float, nargs="+", help="diameters of the d sweep (um)")
    q.add_argument("--out", default="aliasing.csv", help="output CSV (default %(default)s)")
    q.set_defaults(func=cmd_sweep_aliasing)
    return parser


def main(argv=None):
    """Entry point of the ``ipicl`` console script.

    Parameters
    ----------
    argv : list of str, optional
        Arguments after the program name (default ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit code: 0 success, 1 an error reported on stderr (or ``fit`` fitted no frame),
        130 interrupted (Ctrl-C), 143 terminated (SIGTERM). Syntax errors and ``--help`` exit through ``SystemExit`` (argparse).

    Examples
    --------
    >>> from ipicl.cli import main
    >>> main(["system", "show", "--preset", "single_lens"])  # doctest: +ELLIPSIS
    wavelength_m = ...
    0
    """
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    args.argv = argv
    if not getattr(args, "func", None):
        parser.parse_args([*argv, "--help"])
        return 2
    try:
        with _terminate_as_interrupt():
            return args.func(args)
    except (ValueError, _cl.OpenCLUnavailable, OSError) as exc:
        print(f"ipicl {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:
        hint = " (finished frames are kept: rerun with --resume)" if args.command == "fit" else ""
        how = "terminated" if isinstance(exc, _Terminated) else "interrupted"
        print(f"ipicl {args.command}: {how}{hint}", file=sys.stderr)
        return 143 if isinstance(exc, _Terminated) else 130


if __name__ == "__main__":
    sys.exit(main())
