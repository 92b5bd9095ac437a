"""Batches of camera frames: detect, fit, and write a particle table with pictures.

Frames are independent, so they run in parallel: in local processes (``workers``, one OpenCL
context each, BLAS/OpenMP threads set to 1 so that the processes do not oversubscribe the cores),
or on a Dask distributed cluster (``scheduler``). A worker reads its frame, detects (or reads the
boxes it was given), fits the frame with :func:`ipicl.fit_frame` and draws the pictures; it sends
the result back, and the calling process writes it to disk as soon as it arrives:

``OUT/frames/<frame>.csv`` and ``OUT/frames/<frame>.json``
    The frame's particle rows and its record (timings, device, status); the record is written
    last, atomically, and marks the frame finished: ``resume=True`` skips it.
``OUT/pictures/<frame>_overlay.png`` and ``OUT/pictures/<frame>_residual.png``
    See :mod:`ipicl.plots`.
``OUT/particles.csv`` and ``OUT/run.json``
    All frames merged (in the order given), and the run's record; written at the end, also
    when the run is interrupted (then ``"complete": false``).

The columns of the particle table are :data:`COLUMNS` (documented in ``docs/cli.md``).

Dask workers must be able to read the frame (and box) files by the paths given (a shared file
system); the outputs are written by the calling process only.
"""

from concurrent.futures import as_completed
import csv
import dataclasses
import datetime
import hashlib
import inspect
import json
import math
import os
import platform
import sys
import time
import traceback
import warnings
from pathlib import Path

import numpy as np

from ._parallel import process_pool

__all__ = ["fit_frames", "run_frames", "BatchRun", "COLUMNS", "fit_one_frame"]

#: Columns of the particle table, in order: (name, type, meaning).
COLUMNS = (
    ("frame", str, "frame name (file name without its ending)"),
    ("id", int, "particle index within the frame (order of the boxes)"),
    ("x", float, "fitted centre x (m)"),
    ("y", float, "fitted centre y (m)"),
    ("z", float, "fitted depth behind the focal plane (m)"),
    ("d", float, "fitted diameter (m)"),
    ("col", float, "fitted particle centre's column (pixels, system.to_pixels; not its PI's brightest disc)"),
    ("row", float, "fitted particle centre's row (pixels)"),
    ("d_px", float, "PI diameter of the fit, d_PI(z) (pixels)"),
    ("box_col", float, "detection box centre column (pixels)"),
    ("box_row", float, "detection box centre row (pixels)"),
    ("box_d_px", float, "detection box diameter (pixels)"),
    ("box_score", float, "detector score in [0, 1] (1 for given boxes)"),
    ("status", str, "ok, at_bound, low_signal, no_fringes, poor_fit or failed (see ipicl.fit.ParticleFit)"),
    ("mismatch_position", float, "P_pos: -SSIM of the no-interference image"),
    ("mismatch_diameter", float, "P_dia: -correlation of the Fourier magnitudes"),
    ("mismatch_coherent", float, "-SSIM of the image with interference (residual quality)"),
    ("mismatch_total", float, "P_pos + P_dia"),
    ("mismatch_residual", float, "1 - R^2 of the fitted image with interference on the snippet"),
    ("significance", float, "noise sigma by which the particle stands out of its snippet (< 5: low_signal)"),
    ("structure", float, "residual's neighbour correlation in white-noise standard errors (about 1 where the "
                          "model explains the snippet; above about 5 something unmodelled, see docs/fitting.md)"),
    ("u_x", float, "uncertainty of x (m), at most (upper - lower) / sqrt(12) of its search interval"),
    ("u_y", float, "uncertainty of y (m)"),
    ("u_z", float, "uncertainty of z (m)"),
    ("u_d", float, "uncertainty of d (m)"),
    ("amplitude", float, "fitted field amplitude relative to the scattering model's (1 unless --free-amplitude)"),
    ("cluster", int, "overlap cluster index within the frame"),
    ("cluster_size", int, "particles in that cluster"),
    ("evaluations", int, "forward-model evaluations of the final fit"),
    ("seconds", float, "wall time of the particle's final fit (s)"),
    ("message", str, "why the status is not ok"),
)
_TYPES = {name: kind for name, kind, _ in COLUMNS}
_NAMES = [name for name, _, _ in COLUMNS]


# ----------------------------------------------------------------------------------------------
# one frame (runs in a worker)

def _device_line(queue):
    from . import _cl

    d = queue.device
    return f"{d.name.strip()} on {d.platform.name.strip()} (fp64: {'yes' if _cl.has_fp64(d) else 'no'})"


def _devices(backend, device):
    """(queue for the fit or None, line of the fit's device)."""
    from . import _cl

    if backend != "opencl":
        return None, "numpy float64 reference (backend 'numpy')"
    try:
        queue = _cl.get_queue(None, device)
    except _cl.OpenCLUnavailable as exc:
        raise ValueError(f"backend 'opencl' asked for, but OpenCL is unusable here: {exc}") from None
    return queue, _device_line(queue)


def _opencl_line(device):
    """The OpenCL device ``ipicl`` would use here, found without opening a context."""
    from . import _cl

    if not _cl.opencl_enabled():
        return "off (IPICL_OPENCL=0)"
    if os.environ.get("PYOPENCL_CTX") and device is None:
        return f"chosen by PYOPENCL_CTX={os.environ['PYOPENCL_CTX']}"
    found = _cl.devices()
    if not found:
        return "none found"
    if device is not None:
        if not 0 <= device < len(found):
            return f"device index {device} out of range ({len(found)} found)"
        d = found[device]
    else:
        import pyopencl as cl

        d = ([g for g in found if g.type & cl.device_type.GPU] or found)[0]
    return f"{d.name.strip()} on {d.platform.name.strip()} (fp64: {'yes' if _cl.has_fp64(d) else 'no'})"


def _read_boxes(spec):
    from .detect import boxes_from_csv, boxes_from_labelme

    path = Path(spec)
    if not path.is_file():
        raise ValueError(f"boxes file {path} does not exist")
    return boxes_from_labelme(path) if path.suffix.lower() == ".json" else boxes_from_csv(path)


def _rows(key, system, shape, boxes, res):
    col, row = system.to_pixels(res.particles.x, res.particles.y, res.particles.z, shape)
    d_px = np.atleast_1d(system.d_pi(res.particles.z)) / system.pixel_pitch
    cluster_of = {i: (k, len(c)) for k, c in enumerate(res.clusters) for i in c}
    rows = []
    for i, (b, f) in enumerate(zip(boxes, res.fits)):
        m = f.mismatch or {}
        rows.append({
            "frame": key, "id": i,
            "x": float(res.particles.x[i]), "y": float(res.particles.y[i]),
            "z": float(res.particles.z[i]), "d": float(res.particles.d[i]),
            "col": float(np.atleast_1d(col)[i]), "row": float(np.atleast_1d(row)[i]), "d_px": float(d_px[i]),
            "box_col": b.x_px, "box_row": b.y_px, "box_d_px": b.d_px, "box_score": b.score,
            "status": res.status[i],
            "mismatch_position": float(m.get("position", np.nan)),
            "mismatch_diameter": float(m.get("diameter", np.nan)),
            "mismatch_coherent": float(m.get("coherent", np.nan)),
            "mismatch_total": float(m.get("total", np.nan)),
            "mismatch_residual": float(m.get("residual", np.nan)),
            "significance": float(m.get("significance", np.nan)),
            "structure": float(m.get("structure", np.nan)),
            **{f"u_{k}": float(res.uncertainty[k][i]) for k in "xyzd"},
            "amplitude": float(res.amplitude[i]),
            "cluster": cluster_of[i][0], "cluster_size": cluster_of[i][1],
            "evaluations": int(f.evaluations), "seconds": float(f.seconds),
            "message": f.message,
        })
    return rows


#: Largest angle (rad) between the one roll a frame is turned by and the fringe direction
#: :func:`ipicl.detect.fringe_roll_field` puts at one of its boxes before the run says so: 1 degree
#: shifts the fringes of a 60-pixel PI with 10 fringes by a sixth of a period from top to bottom.
ROLL_FIELD_WARN = math.radians(1.0)


def _roll_field_warning(shape, boxes, roll, field):
    """The warning for a frame of ``shape`` turned by one ``roll`` (rad) whose fringe direction
    turns over it (``field``, :func:`ipicl.detect.fringe_roll_field`, or None), or None: where
    the plane is significant (a rate 3 standard errors from 0) and puts a box more than
    ``ROLL_FIELD_WARN`` from the roll."""
    if field is None or not (abs(field["per_col"]) > 3 * field["se_col"] or abs(field["per_row"]) > 3 * field["se_row"]):
        return None
    from .detect import _roll_at

    off = max(abs((_roll_at(field, shape, b.x_px, b.y_px) - roll + math.pi / 2) % math.pi - math.pi / 2)
              for b in boxes)
    if off <= ROLL_FIELD_WARN:
        return None
    return (f"roll: the fringe direction turns over the frame ({math.degrees(field['per_row']) * 1e3:+.1f} deg per "
            f"1000 rows, {math.degrees(field['per_col']) * 1e3:+.1f} per 1000 columns, from {field['n']} PIs); "
            f"turned by one roll of {math.degrees(roll):.2f} deg, PIs lie up to {math.degrees(off):.1f} deg off "
            "the model's fringes, which keep one direction (docs/optics.md, 'A rolled camera')")


def _pictures(image, system, boxes, res, rows, st, max_side):
    from .plots import model_image, overlay, pi_circles, png_bytes, residual_panels

    circles = pi_circles(system, res.particles, image.shape)
    centres = np.array([[r["col"], r["row"]] for r in rows]).reshape(-1, 2)
    labels = [f"{r['d'] * 1e6:.0f}um {r['z'] * 1e3:.2f}mm" for r in rows]
    over = overlay(image, boxes, circles, labels, [r["status"] for r in rows], centres=centres,
                   max_side=max_side)
    model = model_image(system, res.particles, image.shape, image, backend=st.backend, queue=st.queue,
                        precision=st.precision, saturation=st.saturation)
    resid = residual_panels(image, model, max_side=None if max_side is None else int(1.5 * max_side))
    return {"overlay": png_bytes(over), "residual": png_bytes(resid)}


def fit_one_frame(task):
    """Process one frame: read, detect (or read boxes), fit, draw. Never raises.

    Parameters
    ----------
    task : dict
        Made by :func:`run_frames`: ``path``, ``key``, ``system``, ``boxes`` (None: detect; a
        file path; or a list of Box), ``detection`` (keyword arguments of
        :func:`ipicl.detect.detect`), ``box_uncertainty_px``, ``sweeps``, ``settings`` (fields of
        :class:`ipicl.fit.FitSettings`), ``device``, ``pictures`` (bool), ``max_side``, and
        optionally ``roll`` (see :func:`fit_frames`) and ``cluster_workers`` (processes for the
        frame's overlap clusters, numpy backend only: ``fit_frame(workers=...)``).

    Returns
    -------
    dict
        ``key``, ``path``, ``status`` ("done" or "failed"), ``reason``, ``rows`` (list of dict,
        :data:`COLUMNS`), ``n_boxes``, ``seconds`` (read, detect, fit, pictures, total),
        ``device`` (of the fit), ``host``, ``pid``, ``pictures`` (name to PNG bytes), ``warnings``,
        ``roll`` (the frame's roll, rad; 0 when not derotated).
    """
    from .detect import detect, fringe_roll, fringe_roll_field
    from .fit import FitSettings
    from .frame import fit_frame
    from .frames_io import _read_frame, derotate, derotated_boxes, original_pixels

    t0 = time.perf_counter()
    out = _failed(task, "", host=platform.node(), pid=os.getpid())
    stage = "read"
    try:
        settings = dict(task["settings"])
        queue, out["device"] = _devices(settings.get("backend", "numpy"), task["device"])
        if queue is not None:
            settings["queue"] = queue
        st = FitSettings(**settings)
        system = task["system"]
        # the reader's complaints about a file it read go to the frame's record, not bare to stderr
        image, told = _read_frame(task["path"])
        out["warnings"].extend(f"read: {text}" for text in told)
        t1 = time.perf_counter()
        out["seconds"]["read"] = t1 - t0
        stage = "detect"
        spec = task["boxes"]
        roll = task.get("roll")
        if spec is None:
            det = dict(task["detection"])
            # the system sets the radius range only with a depth range; its glare-point pairs
            # are dropped either way (a bubble's two discs are two circles), sought along the
            # roll ("auto": measured)
            boxes = detect(image, system if "z_range_m" in det else None, roll=0.0 if roll is None else roll,
                           **{"glare_partners": True, **det})
            if not boxes:
                raise ValueError("no particle image found by the detector (see the detection settings)")
        elif isinstance(spec, (str, Path)):
            boxes = _read_boxes(spec)
            if not boxes:
                raise ValueError(f"boxes file {spec} holds no box")
        else:
            boxes = list(spec)
        if roll is not None:
            # the model's fringes run along the columns: turn a rolled camera's frame to match.
            # The boxes are found (or given) on the frame as recorded, whose grey levels and
            # noise the detector's statistics expect, and moved with it.
            stage = "roll"
            out["roll"] = fringe_roll(image, boxes) if roll == "auto" else float(roll)
            told = _roll_field_warning(image.shape, boxes, out["roll"], fringe_roll_field(image, boxes))
            if told:
                out["warnings"].append(told)
            if out["roll"]:
                # enlarged to hold all of the recorded frame: no box near a corner falls outside
                recorded_shape = image.shape
                boxes = derotated_boxes(boxes, out["roll"], recorded_shape, expand=True)
                image = derotate(image, out["roll"], expand=True, saturation=st.saturation)
        out["n_boxes"] = len(boxes)
        t2 = time.perf_counter()
        out["seconds"]["detect"] = t2 - t1
        stage = "fit"
        if spec is None:
            # the detector finds the brightest glare point's disc, not the particle centre's image
            settings.setdefault("box_reference", "brightest")
        # an OpenCL queue stays in this process; the numpy path can share clusters out
        workers = task.get("cluster_workers", 1) if queue is None else 1
        res = fit_frame(image, system, boxes, box_uncertainty_px=task["box_uncertainty_px"],
                        sweeps=task["sweeps"], workers=workers, **settings)
        out["rows"] = _rows(task["key"], system, image.shape, boxes, res)
        t3 = time.perf_counter()
        out["seconds"]["fit"] = t3 - t2
        out["status"] = "done"
        if task["pictures"]:
            stage = "pictures"
            try:
                out["pictures"] = _pictures(image, system, boxes, res, out["rows"], st, task["max_side"])
            except Exception as exc:  # pictures are a by-product: a failure there keeps the fit
                out["warnings"].append(f"pictures not drawn: {type(exc).__name__}: {exc}")
            out["seconds"]["pictures"] = time.perf_counter() - t3
        if out["roll"]:
            # the table's pixel coordinates are the recorded frame's (the pictures show the turned one)
            for a, b in (("col", "row"), ("box_col", "box_row")):
                cols, rows = original_pixels([r[a] for r in out["rows"]], [r[b] for r in out["rows"]], out["roll"],
                                             recorded_shape, expand=True)
                for r, c, w in zip(out["rows"], cols, rows):
                    r[a], r[b] = float(c), float(w)
    except Exception as exc:  # a bad frame is reported and the batch goes on
        out["status"] = "failed"
        brief = f"{type(exc).__name__}: {exc}"
        if not isinstance(exc, ValueError) and exc.__traceback__ is not None:
            # unexpected: keep where it came from, for a bug report
            where = traceback.extract_tb(exc.__traceback__)[-1]
            brief += f" (at {Path(where.filename).name}:{where.lineno} in {where.name})"
        out["reason"] = f"{stage}: {brief}"
    out["seconds"]["total"] = time.perf_counter() - t0
    return out


# ----------------------------------------------------------------------------------------------
# the batch (runs in the calling process)

@dataclasses.dataclass
class BatchRun:
    """Result of :func:`run_frames`.

    Attributes
    ----------
    rows : list of dict
        Particle rows of every finished frame (:data:`COLUMNS`), frames in the order given.
    frames : list of dict
        One record per frame (status "done", "failed", "skipped" when resumed, or "pending" when
        interrupted), with its timings and device.
    failed : list of dict
        ``frame``, ``path``, ``reason`` of each failed frame.
    info : dict
        The run record written to ``run.json``.
    seconds : float
        Wall time of the batch.
    """

    rows: list
    frames: list
    failed: list
    info: dict
    seconds: float

    def table(self):
        """The particle table: a pandas DataFrame when pandas is importable, else a dict of columns.

        Returns
        -------
        pandas.DataFrame or dict of str to ndarray of shape (P,)
            Columns :data:`COLUMNS`; float64, int64 and str arrays.
        """
        cols = {}
        for name in _NAMES:
            kind = _TYPES[name]
            vals = [r[name] for r in self.rows]
            cols[name] = np.array(vals, dtype={float: np.float64, int: np.int64, str: str}[kind]) if vals \
                else np.zeros(0, dtype={float: np.float64, int: np.int64, str: "<U1"}[kind])
        try:
            import pandas as pd
        except ImportError:
            return cols
        return pd.DataFrame(cols)


def _versions():
    out = {"python": platform.python_version()}
    for name in ("ipicl", "numpy", "scipy", "pyopencl", "nlopt", "skimage", "threadpoolctl", "distributed"):
        try:
            mod = __import__(name)
            out[name] = getattr(mod, "__version__", "?")
        except ImportError:
            out[name] = None
    return out


def _check_settings(settings, serial):
    from .fit import FitSettings

    fields = {f.name for f in dataclasses.fields(FitSettings)}
    unknown = sorted(set(settings) - fields)
    if unknown:
        raise ValueError(f"settings: unknown fit setting(s) {unknown}; allowed: {sorted(fields)}")
    if settings.get("queue") is not None and not serial:
        raise ValueError("settings: queue cannot be sent to other processes; give device=INDEX and "
                         "backend='opencl' instead (each worker opens its own context)")
    st = FitSettings(**settings)
    record = {k: v for k, v in dataclasses.asdict(st).items() if k != "queue"}
    record["d_range"] = list(record["d_range"])
    return record


def _check_detection(detection, system, labels=None):
    """``detection`` (keyword arguments of :func:`ipicl.detect.detect`) checked before any frame runs.

    Parameters
    ----------
    detection : dict
        The settings; ``z_range_m`` (m) makes the system set the radius range, as in
        :func:`fit_one_frame`.
    system : OpticalSystem
    labels : dict of str to str, optional
        How the messages name a setting (``ipicl fit``: its option), default the setting's name.

    Returns
    -------
    dict
        A copy of ``detection``.

    Raises
    ------
    ValueError
        For an unknown setting (naming the allowed ones) or a value the detector refuses (naming
        the setting, its type as documented and the detector's reason, which gives the range).
    """
    from .detect import check_settings, detect

    # the roll is the run's own setting (run_frames roll), given to the detector from there
    allowed = [p for p in inspect.signature(detect).parameters if p not in ("image", "system", "roll")]
    unknown = sorted(set(detection) - set(allowed))
    if unknown:
        raise ValueError(f"detection: unknown setting(s) {unknown}; allowed: {allowed}")
    labels = labels or {}

    def refused(keys, exc):
        said = ", ".join(f"{labels.get(k, k)}={detection[k]!r}" for k in keys if k in detection)
        types = "; ".join(_documented_type(detect, k) for k in keys if k in detection)
        return ValueError(f"detection: {said} is not allowed: {exc} (ipicl.detect.detect: {types})")

    # the radius range is one check of three settings (with a depth range the system sets it)
    radii = ("min_radius_px", "max_radius_px", "z_range_m")
    if any(k in detection for k in radii):
        try:
            check_settings(system if "z_range_m" in detection else None,
                           **{k: detection[k] for k in radii if k in detection})
        except Exception as exc:  # a malformed value raises whatever its use raises: all mean "refused"
            raise refused(radii, exc) from None
    for key in sorted(set(detection) - set(radii)):
        try:
            check_settings(None, **{key: detection[key]})
        except Exception as exc:
            raise refused([key], exc) from None
    return dict(detection)


def _documented_type(func, name):
    """``name : type`` as ``func``'s numpydoc Parameters section gives it, else ``name``."""
    for line in (func.__doc__ or "").splitlines():
        head, sep, kind = line.strip().partition(" : ")
        if sep and name in (n.strip() for n in head.split(",")):
            return f"{name} : {kind}"
    return name


def _boxes_specs(boxes, paths):
    """Per frame: None (detect), a box file path (str), or a list of Box."""
    from .box import Box

    if boxes is None:
        return [None] * len(paths)
    if isinstance(boxes, (str, Path)):
        p = Path(boxes)
        if p.is_dir():
            specs = []
            for f in paths:
                found = [p / (f.stem + e) for e in (".csv", ".json") if (p / (f.stem + e)).is_file()]
                specs.append(str(found[0]) if found else str(p / (f.stem + ".csv")))
            return specs
        if not p.is_file():
            raise ValueError(f"boxes: {p} is neither a box file nor a folder of them")
        # one file for every frame: a bad one would fail each frame in turn, after reading it
        try:
            found = _read_boxes(p)
        except ValueError as exc:
            raise ValueError(f"boxes: {exc}") from None
        if not found:
            raise ValueError(f"boxes: {p} holds no box")
        return [str(p)] * len(paths)
    boxes = list(boxes)
    if len(boxes) != len(paths):
        raise ValueError(f"boxes must hold one list of Box per frame ({len(paths)}), got {len(boxes)}")
    specs = []
    for i, entry in enumerate(boxes):
        if isinstance(entry, (str, Path)):
            specs.append(str(entry))
            continue
        entry = list(entry)
        if not all(isinstance(b, Box) for b in entry):
            raise ValueError(f"boxes[{i}] must be a box file path or a list of ipicl.Box")
        specs.append(entry)
    return specs


def _keys(paths):
    keys = {}
    for p in paths:
        keys.setdefault(p.stem, []).append(str(p))
    clash = {k: v for k, v in keys.items() if len(v) > 1}
    if clash:
        raise ValueError(f"paths: frame names (file names without ending) must be unique, got {clash}")
    return [p.stem for p in paths]


def _fingerprint(task, system_toml, settings_record):
    spec = task["boxes"]
    boxes = spec if spec is None or isinstance(spec, str) else [dataclasses.astuple(b) for b in spec]
    doc = {"path": str(Path(task["path"]).resolve()), "system": system_toml, "settings": settings_record,
           "detection": task["detection"], "boxes": boxes, "u": task["box_uncertainty_px"], "sweeps": task["sweeps"]}
    if task.get("roll") is not None:
        doc["roll"] = task["roll"]
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _write_atomic(path, data):
    tmp = path.with_name(path.name + ".part")
    tmp.write_bytes(data) if isinstance(data, bytes) else tmp.write_text(data)
    os.replace(tmp, path)


def _csv_text(rows):
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=_NAMES, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


def _read_rows(path):
    with Path(path).open(newline="") as fh:
        return [{k: _TYPES[k](v) for k, v in r.items()} for r in csv.DictReader(fh)]


def _finished(out, key, fingerprint):
    """Rows and record of a frame finished earlier in ``out`` with the same inputs, else None."""
    rec_path, csv_path = out / "frames" / f"{key}.json", out / "frames" / f"{key}.csv"
    if not (rec_path.is_file() and csv_path.is_file()):
        return None
    try:
        rec = json.loads(rec_path.read_text())
    except json.JSONDecodeError:
        return None
    if rec.get("status") != "done":
        return None
    if rec.get("fingerprint") != fingerprint:
        raise ValueError(f"resume: {rec_path} was made from other inputs or settings; use another output "
                         "folder, or run without resume to redo the frame")
    return _read_rows(csv_path), rec


def _results_local(tasks, workers):
    """Yield results as they finish, from ``workers`` spawned processes."""
    with process_pool(workers) as pool:
        futures = {pool.submit(fit_one_frame, t): t for t in tasks}
        for fut in as_completed(futures):
            yield _result_or_failure(fut, futures[fut])


def _results_dask(tasks, scheduler):
    """Yield results as they finish, from a Dask distributed cluster."""
    try:
        import distributed
    except ImportError:
        raise ValueError("scheduler: Dask distributed is not installed (pip install 'ipicl[dask]')") from None
    own = not isinstance(scheduler, distributed.Client)
    try:
        client = distributed.Client(scheduler, set_as_default=False) if own else scheduler
    except (OSError, TimeoutError, ValueError) as exc:
        raise ValueError(f"scheduler: cannot connect to {scheduler!r}: {exc}") from None
    try:
        futures = {client.submit(fit_one_frame, t, pure=False): t for t in tasks}
        for fut in distributed.as_completed(list(futures), loop=client.loop):
            yield _result_or_failure(fut, futures[fut])
    finally:
        if own:
            client.close()


def _failed(task, reason, host="", pid=None):
    """The result of a frame that failed (:func:`fit_one_frame`'s keys): the one record of both
    a frame that fails in its worker and a worker that dies, so the run's records agree."""
    return {"key": task["key"], "path": str(task["path"]), "status": "failed", "reason": reason, "rows": [],
            "n_boxes": 0, "seconds": {}, "device": "", "host": host, "pid": pid, "pictures": {}, "warnings": [],
            "roll": 0.0}


def _result_or_failure(fut, task):
    try:
        return fut.result()
    except Exception as exc:  # the worker died (killed, out of memory): the frame fails, the run goes on
        return _failed(task, f"worker: {type(exc).__name__}: {exc}")


def run_frames(paths, system, *, boxes=None, workers=None, scheduler=None, out=None, resume=False,
               box_uncertainty_px=1.0, sweeps=3, detection=None, pictures=True, max_side=1280, device=None,
               roll=None, progress=None, command=None, **settings):
    """Fit a batch of frames; the engine of :func:`fit_frames` and ``ipicl fit``.

    Parameters are those of :func:`fit_frames`, and:

    progress : callable, optional
        Called in the calling process as ``progress(finished, total, record)`` after each frame
        (``record`` is the frame's entry of ``BatchRun.frames``).
    command : list of str, optional
        Command line recorded in ``run.json``.

    Returns
    -------
    BatchRun
    """
    from .frames_io import frame_paths
    from .systemfile import dumps_system

    t_start = time.perf_counter()
    started = datetime.datetime.now().isoformat(timespec="seconds")
    paths = frame_paths(paths)
    keys = _keys(paths)
    if scheduler is not None and workers is not None:
        raise ValueError("give workers (local processes) or scheduler (Dask), not both")
    if workers is not None and (int(workers) != workers or workers < 1):
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    u = float(box_uncertainty_px)
    if not (np.isfinite(u) and u > 0):
        raise ValueError(f"box_uncertainty_px must be finite and > 0, got {box_uncertainty_px!r}")
    if int(sweeps) != sweeps or sweeps < 1:
        raise ValueError(f"sweeps must be an integer >= 1, got {sweeps!r}")
    if not hasattr(system, "d_pi"):
        raise ValueError(f"system must be an OpticalSystem, got {type(system).__name__}")
    if resume and out is None:
        raise ValueError("resume needs out (the folder of the run to resume)")
    if pictures and out is not None and max_side is not None:
        from .plots import SMALLEST_SIDE_PX

        # checked here, not where each frame's pictures are drawn after its fit
        if not (isinstance(max_side, (int, np.integer)) and max_side >= SMALLEST_SIDE_PX):
            raise ValueError(f"max_side must be an integer >= {SMALLEST_SIDE_PX} pixels or None, got {max_side!r}")
    if roll is not None and not (isinstance(roll, str) and roll == "auto"):
        from .frames_io import _check_angle

        roll = _check_angle(roll, "roll (None, 'auto' or an angle)")
    requested = int(workers) if workers is not None else (os.cpu_count() or 1)
    n_local = min(requested, len(paths))
    serial = scheduler is None and n_local <= 1
    settings_record = _check_settings(settings, serial)
    detection = _check_detection(detection or {}, system)
    system_toml = dumps_system(system)
    specs = _boxes_specs(boxes, paths)

    out = None if out is None else Path(out)
    if out is not None:
        (out / "frames").mkdir(parents=True, exist_ok=True)
        if pictures:
            (out / "pictures").mkdir(exist_ok=True)
    tasks, records, rows_of = [], {}, {}
    for path, key, spec in zip(paths, keys, specs):
        task = {"path": str(path), "key": key, "system": system, "boxes": spec, "detection": detection,
                "box_uncertainty_px": u, "sweeps": int(sweeps), "settings": settings, "device": device,
                "pictures": bool(pictures and out is not None), "max_side": max_side, "roll": roll}
        task["fingerprint"] = _fingerprint(task, system_toml, settings_record)
        done = _finished(out, key, task["fingerprint"]) if resume else None
        if done is not None:
            rows_of[key], rec = done
            records[key] = {**rec, "status": "skipped", "previous_status": rec["status"]}
        else:
            records[key] = {"frame": key, "path": str(path), "status": "pending"}
            tasks.append(task)

    fingerprints = {t["key"]: t["fingerprint"] for t in tasks}
    if scheduler is not None:
        mode, results = "dask", _results_dask(tasks, scheduler)
    elif serial or len(tasks) <= 1:
        if len(tasks) == 1 and requested > 1:
            # one frame to fit and idle cores: they share out its overlap clusters
            tasks[0]["cluster_workers"] = requested
        mode, results = "serial", (fit_one_frame(t) for t in tasks)
    else:
        mode, results = "processes", _results_local(tasks, min(n_local, len(tasks)))
    info = {
        "started": started, "command": command, "versions": _versions(),
        "system_toml": system_toml,
        # detected boxes mark the brightest glare point's disc (fit_one_frame's default then)
        "settings": {"fit": dict(settings_record, box_reference=settings.get("box_reference", "brightest"))
                     if boxes is None else settings_record, "box_uncertainty_px": u, "sweeps": int(sweeps),
                     "detection": detection, "roll": roll,
                     "pictures": {"drawn": bool(pictures and out is not None), "max_side": max_side},
                     "boxes": "detected" if boxes is None else (str(boxes) if isinstance(boxes, (str, Path))
                                                                else "given per frame")},
        "execution": {"mode": mode, "workers": None if scheduler is not None else n_local,
                      "cluster_workers": tasks[0].get("cluster_workers", 1) if mode == "serial" and tasks else 1,
                      "scheduler": None if scheduler is None else str(getattr(scheduler, "scheduler", scheduler)),
                      "host": platform.node(), "pid": os.getpid(), "argv0": sys.argv[0] if sys.argv else None},
    }
    finished = len(paths) - len(tasks)
    try:
        for res in results:
            key = res["key"]
            rec = {k: res[k] for k in ("path", "status", "reason", "n_boxes", "seconds", "device", "host", "pid",
                                       "warnings", "roll")}
            rec["pictures"] = sorted(res["pictures"])
            rec = {"frame": key, **rec, "n_particles": len(res["rows"]),
                   "particles_by_status": _count(r["status"] for r in res["rows"])}
            rec["fingerprint"] = fingerprints[key]
            if res["status"] == "done":
                rows_of[key] = res["rows"]
            if out is not None:
                if res["status"] == "done":
                    _write_atomic(out / "frames" / f"{key}.csv", _csv_text(res["rows"]))
                for name, data in res["pictures"].items():
                    _write_atomic(out / "pictures" / f"{key}_{name}.png", data)
                _write_atomic(out / "frames" / f"{key}.json", json.dumps(rec, indent=1))
            records[key] = rec
            finished += 1
            if progress is not None:
                progress(finished, len(paths), rec)
    finally:
        # also on an interruption: the table and record hold what finished
        rows = [r for key in keys for r in rows_of.get(key, [])]
        frames = [records[key] for key in keys]
        failed = [{"frame": r["frame"], "path": r["path"], "reason": r.get("reason", "")} for r in frames
                  if r["status"] == "failed"]
        seconds = time.perf_counter() - t_start
        complete = all(r["status"] != "pending" for r in frames)
        fitted = [r["seconds"].get("total", np.nan) for r in frames if r["status"] == "done"]
        info.update({
            "finished": datetime.datetime.now().isoformat(timespec="seconds"), "complete": complete,
            "devices": sorted({r.get("device", "") for r in frames if r.get("device")}),
            "opencl_device": _opencl_line(device),
            "totals": {"frames": len(frames), "done": sum(r["status"] == "done" for r in frames),
                       "skipped": sum(r["status"] == "skipped" for r in frames), "failed": len(failed),
                       "pending": sum(r["status"] == "pending" for r in frames), "particles": len(rows),
                       "particles_by_status": _count(r["status"] for r in rows), "seconds": seconds,
                       "seconds_per_frame_mean": float(np.mean(fitted)) if fitted else None},
            "failed": failed, "frames": frames,
        })
        if out is not None:
            _write_atomic(out / "particles.csv", _csv_text(rows))
            _write_atomic(out / "run.json", json.dumps(info, indent=1, default=str))
    return BatchRun(rows, frames, failed, info, seconds)


def _count(items):
    counts = {}
    for s in items:
        counts[s] = counts.get(s, 0) + 1
    return counts


def fit_frames(paths, system, *, boxes=None, workers=None, scheduler=None, out=None, resume=False,
               box_uncertainty_px=1.0, sweeps=3, detection=None, pictures=True, device=None, roll=None, **settings):
    """Fit every particle of a batch of camera frames: the Python mirror of ``ipicl fit``.

    Parameters
    ----------
    paths : str, Path or sequence of them
        Frame files (TIFF, PNG, BMP, ``.npy``; see :func:`ipicl.frames_io.read_frame`) and
        folders of them. Frame names (file names without ending) must be unique.
    system : OpticalSystem
        The optical set-up (e.g. ``ipicl.systemfile.load_system(path)``).
    boxes : None, str, Path or sequence, optional
        None: detect with :func:`ipicl.detect.detect`. A box file (CSV with ``x_px, y_px,
        d_px`` or ``radius_px``, or labelme JSON): the same boxes for every frame. A folder:
        ``<frame>.csv`` or ``<frame>.json`` per frame. A sequence: per frame a list of
        :class:`ipicl.Box` or a box file.
    workers : int, optional
        Local processes (default: the CPU count, at most one per frame; 1 runs in this process).
        With a single frame to fit (numpy backend), they share out its overlap clusters instead
        (:func:`ipicl.fit_frame` ``workers``).
    scheduler : str or distributed.Client, optional
        Dask scheduler address (``"tcp://host:port"``) or client: run the frames on that cluster
        instead of local processes.
    out : str or Path, optional
        Output folder (files: see :mod:`ipicl.pipeline`); None writes nothing.
    resume : bool
        Skip the frames already finished in ``out`` with the same inputs and settings.
    box_uncertainty_px : float
        Trust interval of each box (pixels), > 0.
    sweeps : int
        Passes over each overlap cluster (see :func:`ipicl.fit_frame`).
    detection : dict, optional
        Keyword arguments of :func:`ipicl.detect.detect`; with ``z_range_m`` (m) the system
        sets the PI radius range. Checked before any frame is read: a name or value the
        detector refuses raises ValueError. ``glare_partners`` defaults to True here.
    pictures : bool
        Draw the overlay and residual pictures (only with ``out``).
    device : int, optional
        OpenCL device index (see ``ipicl info``), used with ``backend="opencl"``.
    roll : None, "auto" or float, optional
        Roll of the camera about its optical axis: the angle (rad, in [-pi/2, pi/2], from +x
        towards +y) of the direction across the recorded fringes. The model's fringes run
        along the columns, so each frame is turned by this angle before the fit, enlarged to
        hold all of it (:func:`ipicl.frames_io.derotate`, ``expand=True``); ``"auto"``
        measures it per frame on its boxes (:func:`ipicl.detect.fringe_roll`). The boxes are found (or given) on the frame as
        recorded and moved with the turn: the detector's statistics expect the camera's grey
        levels (on the turned, interpolated fj_ipi frames its F1 drops from 0.866 to 0.824).
        The fit works on the turned frame, whose axes are the system's x, y; the table's
        pixel coordinates (``col``, ``row``, ``box_*``) are the recorded frame's, the pictures
        show the turned frame, and ``run.json`` records each frame's angle. None (default):
        no turn.
    **settings
        Fields of :class:`ipicl.fit.FitSettings` (e.g. ``d_range=(20e-6, 300e-6)``,
        ``polish=False``, ``ensemble=0``).

    Returns
    -------
    pandas.DataFrame or dict of str to ndarray of shape (P,)
        One row per particle per finished frame, columns :data:`COLUMNS` (SI units, pixels
        where named ``_px``/``col``/``row``). A DataFrame when pandas is importable, else a dict
        of numpy columns. Failed frames have no rows; ``run.json`` in ``out`` lists them.

    Warns
    -----
    RuntimeWarning
        Where frames failed: how many, and each one's name and reason (the table alone would
        not show them).

    Raises
    ------
    ValueError
        Bad settings (the message names the parameter), clashing frame names, or an
        unreachable scheduler. A bad frame does not raise: it is skipped and recorded.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> import numpy as np
    >>> from ipicl import presets, synth, Box
    >>> from ipicl.pipeline import fit_frames
    >>> s = presets.bubble_tank()
    >>> img, truth = synth.dense_frame(s, n=1, shape=(96, 112), seed=3, noise_var=0.0,
    ...                                z_range=(2e-3, 3e-3))
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "f0.npy"
    >>> np.save(path, img)
    >>> col, row = s.to_pixels(truth.x, truth.y, truth.z, img.shape)
    >>> box = Box(col[0], row[0], s.d_pi(truth.z[0]) / s.pixel_pitch)
    >>> table = fit_frames([path], s, boxes=[[box]], workers=1, sweeps=1, polish=False, ensemble=0)
    >>> table["frame"].tolist(), bool(abs(table["z"][0] - truth.z[0]) < 2e-4)
    (['f0'], True)
    """
    run = run_frames(paths, system, boxes=boxes, workers=workers, scheduler=scheduler, out=out, resume=resume,
                     box_uncertainty_px=box_uncertainty_px, sweeps=sweeps, detection=detection,
                     pictures=pictures, device=device, roll=roll, **settings)
    if run.failed:
        warnings.warn(f"{len(run.failed)} of {len(run.frames)} frames failed and have no rows: "
                      + "; ".join(f"{f['frame']}: {f['reason']}" for f in run.failed), RuntimeWarning, stacklevel=2)
    return run.table()
