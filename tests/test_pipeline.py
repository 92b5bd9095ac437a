"""Batches of frames: frame reading, pictures, fit_frames serial / local processes / Dask, resume."""

import json

import numpy as np
import pytest

from ipicl import Box, presets, synth
from ipicl.frames_io import frame_paths, read_frame
from ipicl.pipeline import COLUMNS, fit_frames, run_frames
from ipicl.plots import model_image, overlay, pi_circles, residual_panels

SYSTEM = presets.bubble_tank()
SHAPE = (112, 128)
# The fastest fit that still exercises every stage the pipeline touches: ~1 s per particle.
FAST = dict(polish=False, ensemble=0, sweeps=1)


def make_frames(folder, n, fmt="tif", seed=0, particles=1):
    """Write n small noisy one-bubble frames and their true boxes (folder/boxes/NAME.csv).

    Returns the frame paths and the truth (Particles) of each frame.
    """
    import imageio.v3 as iio
    import tifffile

    from ipicl.io import write_table

    folder.mkdir(parents=True, exist_ok=True)
    (folder / "boxes").mkdir(exist_ok=True)
    paths, truths = [], []
    for k in range(n):
        img, truth = synth.dense_frame(SYSTEM, n=particles, shape=SHAPE, seed=seed + k, z_range=(2e-3, 2.8e-3),
                                       d_range=(60e-6, 250e-6), noise_var=0.003, noise_mean=0.05, overlap=False)
        counts = np.round(60000 * img).astype(np.uint16)
        path = folder / f"f{k:02d}.{fmt}"
        if fmt == "tif":
            tifffile.imwrite(path, counts)
        elif fmt == "png":
            iio.imwrite(path, counts)
        else:
            np.save(path, img)
        col, row = SYSTEM.to_pixels(truth.x, truth.y, truth.z, SHAPE)
        write_table(folder / "boxes" / f"f{k:02d}.csv",
                    {"x_px": col + 0.4, "y_px": row - 0.3, "d_px": SYSTEM.d_pi(truth.z) / SYSTEM.pixel_pitch + 0.5})
        paths.append(path)
        truths.append(truth)
    return paths, truths


def _same_tables(a, b):
    for name, kind, _ in COLUMNS:
        if name == "seconds":
            continue
        if kind is float:
            np.testing.assert_allclose(np.asarray(a[name], float), np.asarray(b[name], float), rtol=1e-9,
                                       atol=1e-15, equal_nan=True, err_msg=name)
        else:
            assert list(a[name]) == list(b[name]), name


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    return make_frames(tmp_path_factory.mktemp("frames"), 4)


# ---------------------------------------------------------------------------------------------
# frame reading

def test_read_frame_formats(tmp_path):
    import imageio.v3 as iio
    import tifffile

    grey = (np.arange(24 * 30).reshape(24, 30) % 251).astype(np.uint8)
    tifffile.imwrite(tmp_path / "a.tif", grey.astype(np.uint16) * 200)
    iio.imwrite(tmp_path / "b.png", grey)
    iio.imwrite(tmp_path / "c.bmp", grey)
    rgb = np.stack([grey, grey // 2, np.zeros_like(grey)], axis=-1)
    iio.imwrite(tmp_path / "d.png", rgb)
    a = read_frame(tmp_path / "a.tif")
    assert a.dtype == np.float64 and a.shape == (24, 30) and a.max() == 250 * 200
    np.testing.assert_array_equal(read_frame(tmp_path / "b.png"), grey)
    np.testing.assert_array_equal(read_frame(tmp_path / "c.bmp"), grey)
    np.testing.assert_allclose(read_frame(tmp_path / "d.png"), 0.2125 * grey + 0.7154 * (grey // 2))


@pytest.mark.parametrize("name, content, message", [
    ("empty.png", b"", "empty"),
    ("junk.png", b"not an image at all" * 10, "cannot be read"),
    ("junk.tif", b"II*\x00garbage" * 10, "cannot be read"),
    ("missing.png", None, "no such file"),
])
def test_read_frame_bad_files_name_the_file(tmp_path, name, content, message):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(ValueError, match=message) as err:
        read_frame(path)
    assert name in str(err.value)


def test_read_frame_rejects_stacks_and_tiny_images(tmp_path):
    import tifffile

    tifffile.imwrite(tmp_path / "stack.tif", np.zeros((3, 16, 16), np.uint16), photometric="minisblack")
    with pytest.raises(ValueError, match="stack.tif.*shape"):
        read_frame(tmp_path / "stack.tif")
    np.save(tmp_path / "tiny.npy", np.zeros((4, 40)))
    with pytest.raises(ValueError, match="tiny.npy.*too small"):
        read_frame(tmp_path / "tiny.npy")
    np.save(tmp_path / "nan.npy", np.full((10, 10), np.nan))
    with pytest.raises(ValueError, match="nan.npy.*NaN"):
        read_frame(tmp_path / "nan.npy")


def test_frame_paths_expands_folders(tmp_path):
    for name in ("b.tif", "a.PNG", "c.txt"):
        (tmp_path / name).write_bytes(b"x")
    assert [p.name for p in frame_paths([tmp_path, tmp_path / "c.txt"])] == ["a.PNG", "b.tif", "c.txt"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="holds no frame"):
        frame_paths([tmp_path / "empty"])
    with pytest.raises(ValueError, match="at least one"):
        frame_paths([])


# ---------------------------------------------------------------------------------------------
# pictures

def test_model_image_fits_gain_and_background():
    import ipicl

    parts = ipicl.Particles([-3e-4, 3e-4], [0.0, 0.0], [2.5e-3, 2.5e-3], [80e-6, 150e-6])
    # different gains per particle: illumination varies over a real frame
    a = ipicl.render(SYSTEM, parts[0], SHAPE, backend="numpy")
    b = ipicl.render(SYSTEM, parts[1], SHAPE, backend="numpy")
    obs = 3.0 * a / a.max() + 1.0 * b / b.max() + 0.2
    model = model_image(SYSTEM, parts, SHAPE, obs)
    assert np.sqrt(np.mean((model - obs) ** 2)) < 0.02 * obs.std()


def test_overlay_and_residual_pictures():
    img = np.random.default_rng(0).random((300, 900))
    rgb = overlay(img, [Box(100, 100, 40)], np.array([[100, 100, 42.0], [400, 150, 30.0]]), ["a", "b"],
                  ["ok", "poor_fit"], max_side=450)
    # the frame scaled to 450 px wide, over an 18 px legend strip (10 px font + 8)
    assert rgb.shape == (150 + 18, 450, 3) and rgb.dtype == np.uint8
    assert rgb[150:].mean() < rgb[:150].mean()  # black but for the legend's letters
    assert residual_panels(img, img, max_side=600).shape[1] <= 600
    with pytest.raises(ValueError, match="labels and status"):
        overlay(img, circles=np.zeros((2, 3)), labels=["one"])
    with pytest.raises(ValueError, match="max_side"):
        overlay(img, max_side=10)


def test_pi_circles_follow_the_brightest_glare_point():
    import ipicl

    big = ipicl.Particles(0.0, 0.0, 3e-3, 280e-6)
    (col, row, d), = pi_circles(SYSTEM, big, SHAPE)
    c0, r0 = SYSTEM.to_pixels(0.0, 0.0, 3e-3, SHAPE)
    # a large bubble's reflection disc sits well off its centre, along the scattering plane (x)
    assert abs(col - c0) > 5 and abs(row - r0) < 1e-6
    assert d == pytest.approx(SYSTEM.d_pi(3e-3) / SYSTEM.pixel_pitch)


# ---------------------------------------------------------------------------------------------
# batches

def test_fit_frames_api(frames, tmp_path):
    paths, truths = frames
    table = fit_frames(paths[:2], SYSTEM, boxes=paths[0].parent / "boxes", workers=1, box_uncertainty_px=1.5,
                       **FAST)
    assert set(name for name, _, _ in COLUMNS) <= set(table.keys())
    assert table["frame"].tolist() == ["f00", "f01"]
    for k in range(2):
        assert abs(table["z"][k] - truths[k].z[0]) < 1e-4
        assert abs(table["d"][k] - truths[k].d[0]) < 10e-6
    assert not (tmp_path / "particles.csv").exists()


def test_fit_frames_boxes_per_frame_as_lists(frames):
    paths, truths = frames
    col, row = SYSTEM.to_pixels(truths[0].x, truths[0].y, truths[0].z, SHAPE)
    box = Box(col[0], row[0], SYSTEM.d_pi(truths[0].z[0]) / SYSTEM.pixel_pitch)
    table = fit_frames(paths[:1], SYSTEM, boxes=[[box]], workers=1, **FAST)
    assert table["status"].tolist() == ["ok"]


def test_fit_frames_warns_of_the_frames_that_failed(frames, tmp_path):
    paths, _ = frames
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not a picture")
    with pytest.warns(RuntimeWarning, match=r"1 of 2 frames failed and have no rows: broken: "):
        table = fit_frames([paths[0], bad], SYSTEM, boxes=[paths[0].parent / "boxes" / "f00.csv"] * 2, workers=1,
                           **FAST)
    assert table["frame"].tolist() == ["f00"]


def test_a_worker_that_dies_fails_its_frames_and_the_run_goes_on(tmp_path):
    """A worker killed (for memory, or an unguarded script's worker dying as it starts) fails
    its frames with the reason; the run's records keep every field of a failed frame."""
    from helpers import run_script

    done = run_script(
        tmp_path,
        "import numpy as np\n"
        "from ipicl import presets, synth\n"
        "from ipicl.pipeline import run_frames\n"
        "system = presets.bubble_tank()\n"
        "img, _ = synth.dense_frame(system, n=1, shape=(96, 112), seed=3, noise_var=0.0, z_range=(2e-3, 3e-3))\n"
        "paths = [f'f{k}.npy' for k in range(2)]\n"
        "for p in paths:\n"
        "    np.save(p, img)\n"
        "run = run_frames(paths, system, workers=2, polish=False, ensemble=0, sweeps=1)\n"
        "print('failed', len(run.failed), run.failed[0]['reason'].split(':')[1].strip())\n")
    assert done.returncode == 0, done.stderr
    assert "failed 2 BrokenProcessPool" in done.stdout


@pytest.mark.parametrize("kwargs, message", [
    (dict(workers=0), "workers"),
    (dict(workers=2, scheduler="tcp://127.0.0.1:1"), "not both"),
    (dict(box_uncertainty_px=-1), "box_uncertainty_px"),
    (dict(sweeps=0), "sweeps"),
    (dict(resume=True), "resume needs out"),
    (dict(no_such_setting=1), "no_such_setting"),
    (dict(d_range=(3e-4, 1e-4)), "d_range"),
    (dict(detection={"radius": 3}), "detection"),
    (dict(boxes=[[]]), "one list of Box per frame"),
])
def test_fit_frames_bad_settings_name_the_parameter(frames, kwargs, message):
    paths, _ = frames
    with pytest.raises(ValueError, match=message):
        fit_frames(paths[:2], SYSTEM, **kwargs)


def test_duplicate_frame_names_are_refused(tmp_path, frames):
    paths, _ = frames
    other = tmp_path / "other"
    other.mkdir()
    (other / paths[0].name).write_bytes(paths[0].read_bytes())
    with pytest.raises(ValueError, match="unique"):
        fit_frames([paths[0], other / paths[0].name], SYSTEM, workers=1)


def test_local_processes_give_the_serial_table(frames, tmp_path):
    paths, _ = frames
    boxes = paths[0].parent / "boxes"
    serial = fit_frames(paths[:3], SYSTEM, boxes=boxes, workers=1, **FAST)
    run = run_frames(paths[:3], SYSTEM, boxes=boxes, workers=2, out=tmp_path, pictures=False, **FAST)
    assert run.info["execution"]["mode"] == "processes"
    assert len({f["pid"] for f in run.frames}) >= 1 and all(f["pid"] != run.info["execution"]["pid"]
                                                            for f in run.frames)
    _same_tables(serial, run.table())


def test_interrupted_run_keeps_what_finished_and_resumes(frames, tmp_path):
    paths, _ = frames
    boxes = paths[0].parent / "boxes"

    def stop_after_first(done, total, rec):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_frames(paths[:2], SYSTEM, boxes=boxes, workers=1, out=tmp_path, pictures=False,
                   progress=stop_after_first, **FAST)
    info = json.loads((tmp_path / "run.json").read_text())
    assert info["complete"] is False and info["totals"]["done"] == 1 and info["totals"]["pending"] == 1
    assert (tmp_path / "particles.csv").read_text().count("\n") == 2  # header + one particle
    first = (tmp_path / "frames" / "f00.json").stat().st_mtime_ns
    run = run_frames(paths[:2], SYSTEM, boxes=boxes, workers=1, out=tmp_path, resume=True, pictures=False, **FAST)
    assert [f["status"] for f in run.frames] == ["skipped", "done"]
    assert (tmp_path / "frames" / "f00.json").stat().st_mtime_ns == first
    assert run.info["complete"] is True and len(run.rows) == 2
    with pytest.raises(ValueError, match="other inputs or settings"):
        run_frames(paths[:2], SYSTEM, boxes=boxes, workers=1, out=tmp_path, resume=True, pictures=False,
                   **{**FAST, "sweeps": 2})


def test_dask_local_cluster_two_workers_four_frames(frames, tmp_path):
    distributed = pytest.importorskip("distributed")
    paths, _ = frames
    boxes = paths[0].parent / "boxes"
    serial = fit_frames(paths, SYSTEM, boxes=boxes, workers=1, **FAST)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=40) as cluster:
        run = run_frames(paths, SYSTEM, boxes=boxes, scheduler=cluster.scheduler_address, out=tmp_path,
                         pictures=False, **FAST)
    assert run.info["execution"]["mode"] == "dask" and run.info["totals"]["done"] == 4
    _same_tables(serial, run.table())
    assert len(json.loads((tmp_path / "run.json").read_text())["frames"]) == 4


def test_unreachable_scheduler_is_a_clear_error(frames):
    pytest.importorskip("distributed")
    paths, _ = frames
    import dask

    with dask.config.set({"distributed.comm.timeouts.connect": "2s"}):
        with pytest.raises(ValueError, match="scheduler"):
            fit_frames(paths[:1], SYSTEM, scheduler="tcp://127.0.0.1:9", **FAST)


@pytest.mark.slow
def test_fifty_frame_synthetic_experiment_in_parallel(tmp_path):
    """A whole experiment: 50 frames of 2 bubbles, local processes, accuracy against the truth."""
    paths, truths = make_frames(tmp_path / "exp", 50, particles=2, seed=100)
    run = run_frames(paths, SYSTEM, boxes=tmp_path / "exp" / "boxes", out=tmp_path / "fit", box_uncertainty_px=1.5,
                     sweeps=1, ensemble=0)
    assert run.info["totals"]["done"] == 50 and len(run.rows) == 100
    err_z = []
    for path, truth in zip(paths, truths):
        rows = [r for r in run.rows if r["frame"] == path.stem]
        z = np.array([r["z"] for r in rows])
        err_z.extend(np.abs(z - truth.z))
    assert np.median(err_z) < 50e-6
    assert len(list((tmp_path / "fit" / "pictures").glob("*_overlay.png"))) == 50


# ---------------------------------------------------------------------------------------------
# a camera rolled about its optical axis
def test_derotate_and_pixel_maps_agree():
    from ipicl.frames_io import derotate, derotated_pixels, original_pixels

    img = np.zeros((61, 80))
    a = np.radians(25.0)
    for expand, (row0, col0) in ((False, (12, 57)), (True, (2, 77))):
        # with expand even a corner pixel stays in the turned frame
        img[:] = 0.0
        img[row0, col0] = 1.0
        out = derotate(img, a, expand=expand)
        assert out.shape == ((90, 99) if expand else img.shape)
        c, r = derotated_pixels(col0, row0, a, img.shape, expand=expand)
        peak = np.unravel_index(np.argmax(out), out.shape)
        assert abs(peak[0] - r) < 0.75 and abs(peak[1] - c) < 0.75
        back = original_pixels(c, r, a, img.shape, expand=expand)
        np.testing.assert_allclose(back, (col0, row0), atol=1e-12)
    np.testing.assert_array_equal(derotate(img, 0.0), img)
    with pytest.raises(ValueError, match="angle"):
        derotate(img, 2.0)


def test_fringe_roll_measures_the_tilt_of_rendered_fringes(frames):
    from ipicl.detect import fringe_roll
    from ipicl.frames_io import derotate, original_pixels

    paths, truths = frames
    img, truth = read_frame(paths[1]), truths[1]  # d = 241 um: a dozen fringes
    col, row = SYSTEM.to_pixels(truth.x, truth.y, truth.z, SHAPE)
    d_px = SYSTEM.d_pi(truth.z[0]) / SYSTEM.pixel_pitch
    for deg in (0.0, -9.0, 5.0):
        tilted = derotate(img, -np.radians(deg))  # the fringes (and the PI about the centre) turned by deg
        c, r = original_pixels(col, row, np.radians(deg), SHAPE)
        # one noisy 36-pixel PI: noise moves the estimate by a few tenths of a degree
        assert abs(np.degrees(fringe_roll(tilted, [Box(c[0], r[0], d_px)])) - deg) < 1.0
    with pytest.raises(ValueError, match="no particle image"):
        fringe_roll(np.zeros((40, 40)) + np.arange(40.0), [])


def test_fringe_roll_reads_near_nyquist_fringes_from_their_spectra(frames):
    """Fringes at 0.37-0.44 cycles per pixel (frames 0, 2, 3), which the gradient tensor's
    Gaussian derivatives all but lose, read from their spectral peak; a PI with under 3 fringes
    (frame 1) is left to the tensor."""
    from ipicl.detect import fringe_roll
    from ipicl.frames_io import derotate, original_pixels

    paths, truths = frames
    for k in (0, 2, 3):
        img, truth = read_frame(paths[k]), truths[k]
        col, row = SYSTEM.to_pixels(truth.x, truth.y, truth.z, SHAPE)
        d_px = SYSTEM.d_pi(truth.z[0]) / SYSTEM.pixel_pitch
        for deg in (6.0, -3.0):
            tilted = derotate(img, -np.radians(deg))
            c, r = original_pixels(col, row, np.radians(deg), SHAPE)
            box = [Box(c[0], r[0], d_px)]
            assert abs(np.degrees(fringe_roll(tilted, box)) - deg) < 0.4
            assert fringe_roll(tilted, box) == fringe_roll(tilted, box, method="spectrum")
    img, truth = read_frame(paths[1]), truths[1]
    col, row = SYSTEM.to_pixels(truth.x, truth.y, truth.z, SHAPE)
    box = [Box(col[0], row[0], SYSTEM.d_pi(truth.z[0]) / SYSTEM.pixel_pitch)]
    assert fringe_roll(img, box) == fringe_roll(img, box, method="tensor")
    with pytest.raises(ValueError, match="3 fringes"):
        fringe_roll(img, box, method="spectrum")
    with pytest.raises(ValueError, match="method must be"):
        fringe_roll(img, box, method="fft")


def test_fringe_roll_of_a_dense_frame_ignores_a_spurious_box():
    from ipicl.detect import fringe_roll
    from ipicl.frames_io import derotate, original_pixels

    shape = (400, 400)
    img, truth = synth.dense_frame(SYSTEM, n=12, shape=shape, seed=0, noise_var=0.001)
    col, row = SYSTEM.to_pixels(truth.x, truth.y, truth.z, shape)
    d_px = SYSTEM.d_pi(truth.z) / SYSTEM.pixel_pitch
    roll = np.radians(4.0)
    tilted = derotate(img, -roll)
    c, r = original_pixels(col, row, roll, shape)
    boxes = [Box(a, b, d) for a, b, d in zip(c, r, d_px)]
    assert abs(np.degrees(fringe_roll(tilted, boxes) - roll)) < 0.1
    # more boxes on noise-free fringes at 30 degrees than PIs with fringes, each of a score far
    # below the PIs': a plain median would read 30
    yy, xx = np.indices(shape)
    tilt = np.radians(30.0)
    stripes = 0.5 * (1 + np.cos(2 * np.pi * 0.2 * (np.cos(tilt) * xx + np.sin(tilt) * yy)))
    patch = np.hypot(xx - 30, yy - 30) < 25
    spurious = np.where(patch, stripes, tilted)
    weak = [Box(30, 30, 50, score=0.05)] * 15
    assert abs(np.degrees(fringe_roll(spurious, boxes + weak) - roll)) < 0.1


def _striped_discs(shape, tilt_deg, freq=0.15, radius=30, step=130):
    """Discs of fringes on a grid over ``shape``, each turned by ``tilt_deg(col, row)``, and their boxes."""
    yy, xx = np.indices(shape)
    frame, boxes = np.zeros(shape), []
    for cy in range(radius + 10, shape[0] - radius - 10, step):
        for cx in range(radius + 10, shape[1] - radius - 10, step):
            tilt = np.radians(tilt_deg(cx, cy))
            phase = 2 * np.pi * freq * (np.cos(tilt) * xx + np.sin(tilt) * yy)
            frame += (np.hypot(xx - cx, yy - cy) < radius) * (1 + np.cos(phase))
            boxes.append(Box(float(cx), float(cy), 2.0 * radius))
    return frame, boxes


@pytest.mark.parametrize("base", [5.0, 89.5])
def test_fringe_roll_field_reads_a_fringe_direction_that_turns_over_the_frame(base):
    from ipicl.detect import fringe_roll, fringe_roll_field
    from ipicl.pipeline import _roll_field_warning

    shape = (560, 700)
    r0, c0 = (shape[0] - 1) / 2, (shape[1] - 1) / 2
    # 4 degrees per 1000 rows and -1 per 1000 columns, as the fj_ipi frames (roll_field.md); at
    # 89.5 degrees the directions cross +-90 and must not fold apart
    frame, boxes = _striped_discs(shape, lambda c, r: base + 4e-3 * (r - r0) - 1e-3 * (c - c0))
    field = fringe_roll_field(frame, boxes)
    assert field["n"] == len(boxes) == 20
    assert abs(np.degrees(field["per_row"]) * 1e3 - 4.0) < 0.1
    assert abs(np.degrees(field["per_col"]) * 1e3 + 1.0) < 0.1
    assert abs((np.degrees(field["angle"]) - base + 90) % 180 - 90) < 0.05
    told = _roll_field_warning(shape, boxes, fringe_roll(frame, boxes), field)
    assert told is not None and "turns over the frame" in told and "+4.0 deg per 1000 rows" in told
    # one direction over the frame: no rate, no warning
    flat, boxes = _striped_discs(shape, lambda c, r: base)
    field = fringe_roll_field(flat, boxes)
    assert abs(np.degrees(field["per_row"])) * 1e3 < 0.05 and abs(np.degrees(field["per_col"])) * 1e3 < 0.05
    assert _roll_field_warning(shape, boxes, fringe_roll(flat, boxes), field) is None
    assert fringe_roll_field(flat, boxes[:5]) is None
    # PIs on both sides of +-90 degrees: their directions meet there, not at 0 (a median of the
    # raw angles, -89.5 ... 88.5, would have read 88.5 or -88.5)
    both, boxes = _striped_discs(shape, lambda c, r: (88.5, 89.5, 90.5, 91.5)[(c // 130 + r // 130) % 4])
    assert abs(np.degrees(fringe_roll(both, boxes)) % 180 - 90) < 0.75
    for bad in (dict(min_score=1.5), dict(min_score=True), dict(min_pis=3), dict(min_pis=6.0)):
        with pytest.raises(ValueError, match="min_"):
            fringe_roll_field(flat, boxes, **bad)


def test_a_rolled_frame_is_turned_back_before_the_fit(frames, tmp_path):
    from ipicl.detect import detect
    from ipicl.frames_io import derotate, original_pixels

    paths, truths = frames
    a = np.radians(6.0)
    path = tmp_path / "rolled.npy"
    np.save(path, derotate(read_frame(paths[1]), -a))
    truth = truths[1]
    col, row = SYSTEM.to_pixels(truth.x, truth.y, truth.z, SHAPE)
    # the box and the expected pixel position are the recorded (rolled) frame's
    c_rec, r_rec = original_pixels(col, row, a, SHAPE)
    box = Box(float(c_rec[0]) + 0.4, float(r_rec[0]) - 0.3, SYSTEM.d_pi(truth.z[0]) / SYSTEM.pixel_pitch + 0.5)
    # polished: the 1 um on d is the polish's accuracy (u_d 0.25 um on this frame unrolled); without
    # it d is known to its search interval only, and lands 1.1 um off on the unrolled frame too
    precise = dict(FAST, polish=True)
    plain = run_frames([path], SYSTEM, boxes=[[box]], workers=1, box_uncertainty_px=1.5, **precise)
    turned = run_frames([path], SYSTEM, boxes=[[box]], workers=1, box_uncertainty_px=1.5, roll="auto",
                        out=tmp_path / "out", **precise)
    (p,), (t,) = plain.rows, turned.rows
    assert abs(np.degrees(turned.frames[0]["roll"]) - 6.0) < 1.0
    assert json.loads((tmp_path / "out" / "run.json").read_text())["settings"]["roll"] == "auto"
    assert t["mismatch_residual"] < 0.5 * p["mismatch_residual"]
    assert abs(t["d"] - truth.d[0]) < 1e-6 and abs(t["z"] - truth.z[0]) < 5e-5
    assert abs(t["col"] - c_rec[0]) < 0.5 and abs(t["row"] - r_rec[0]) < 0.5
    # detected on the recorded frame (its boxes, in its pixels, are the table's), then turned
    # (without a depth range the radius range is the detector's own, and a bubble's weaker
    # glare-point disc is dropped all the same, paired along the measured roll)
    rows = run_frames([path], SYSTEM, workers=1, box_uncertainty_px=1.5, roll="auto", out=tmp_path / "det",
                      pictures=False, **FAST).rows
    # run.json records the box reference the detected boxes were fitted with
    assert json.loads((tmp_path / "det" / "run.json").read_text())["settings"]["fit"]["box_reference"] == "brightest"
    recorded = detect(read_frame(path), roll="auto", glare_partners=True)
    assert len(recorded) == len(detect(read_frame(path))) - 1
    assert len(rows) == len(recorded)
    for r, b in zip(rows, recorded):
        assert abs(r["box_col"] - b.x_px) < 1e-9 and abs(r["box_row"] - b.y_px) < 1e-9
    # with the system, the bubble's weaker glare-point disc is paired along the measured roll,
    # which along the rows it is not (its two discs differ by 3 px in row)
    z_range = (2e-3, 2.8e-3)
    assert len(detect(read_frame(path), SYSTEM, z_range_m=z_range)) == 2
    rows = run_frames([path], SYSTEM, workers=1, box_uncertainty_px=1.5, roll="auto",
                      detection={"z_range_m": z_range}, **FAST).rows
    best = max(recorded, key=lambda b: b.score)  # the brighter glare disc is the one kept
    assert len(rows) == 1 and abs(rows[0]["box_col"] - best.x_px) < 1 and abs(rows[0]["box_row"] - best.y_px) < 1
    with pytest.raises(ValueError, match="roll"):
        run_frames([path], SYSTEM, boxes=[[box]], workers=1, roll=3.0)
