"""Tests of ipicl.detect: synthetic frames with known PIs, bad input, readers, real frames."""

import json
from pathlib import Path

import numpy as np
import pytest

import ipicl
from ipicl import Box, presets, synth
from ipicl.detect import boxes_from_csv, boxes_from_labelme, detect, match_circles

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "fj_ipi"

# (x, y, radius, peak amplitude, fringe period, fringe angle): x = column, y = row, pixels.
PIS = [(110.3, 100.7, 27.0, 120, 7.0, 0.1), (300.6, 90.2, 28.0, 90, 6.0, -0.2),
       (500.1, 120.4, 26.5, 8, 8.0, 0.0),     # dim: mean 4 over noise sigma 3
       (120.2, 330.5, 27.5, 100, 7.5, 0.3), (150.9, 355.1, 26.0, 60, 6.5, 0.1),  # overlap
       (350.4, 330.8, 28.5, 80, 7.0, -0.1), (392.2, 300.3, 27.0, 110, 5.5, 0.2),  # overlap
       (560.7, 380.6, 27.0, 50, 9.0, 0.0)]


def synthetic_frame(seed, noise=3.0, pis=PIS, shape=(480, 640)):
    """Fringed discs (intensities add where they overlap) on a gradient, with Gaussian noise."""
    rng = np.random.default_rng(seed)
    yy, xx = np.indices(shape, dtype=float)
    img = 20.0 + 0.08 * xx + 0.05 * yy
    for x, y, r, a, p, th in pis:
        inside = np.clip(r - np.hypot(xx - x, yy - y) + 0.5, 0.0, 1.0)
        phase = 2 * np.pi * ((xx - x) * np.cos(th) + (yy - y) * np.sin(th)) / p
        img += a * inside * 0.5 * (1.0 + np.cos(phase + rng.uniform(0, 2 * np.pi)))
    img += rng.normal(0.0, noise, shape)
    return img, np.array([p[:3] for p in pis])




def as_array(boxes):
    return np.array([[b.x_px, b.y_px, b.d_px / 2] for b in boxes]).reshape(-1, 3)


@pytest.fixture(scope="module", params=[0, 1])
def synthetic(request):
    img, gt = synthetic_frame(request.param)
    return img, gt, detect(img)


def test_every_synthetic_pi_found_accurately(synthetic):
    img, gt, boxes = synthetic
    det = as_array(boxes)
    pairs = match_circles(det, gt, 10.0)
    assert sorted(pairs[:, 1]) == list(range(len(gt))), "some PI was not found"
    centre_err = np.hypot(*(det[pairs[:, 0], :2] - gt[pairs[:, 1], :2]).T)
    d_err = np.abs(det[pairs[:, 0], 2] - gt[pairs[:, 1], 2]) / gt[pairs[:, 1], 2]
    assert centre_err.max() < 2.0
    assert d_err.max() < 0.05


def test_no_box_splits_a_pi(synthetic):
    # A split shows as a second box centred inside the PI, or a smaller box within its disc.
    img, gt, boxes = synthetic
    det = as_array(boxes)
    dist = np.hypot(det[:, None, 0] - gt[None, :, 0], det[:, None, 1] - gt[None, :, 1])
    per_pi = (dist < 0.6 * gt[None, :, 2]).sum(axis=0)
    assert per_pi.tolist() == [1] * len(gt)
    contained = dist + det[:, None, 2] < gt[None, :, 2] * 0.9
    assert not contained.any()


def test_true_pis_outscore_extra_boxes(synthetic):
    img, gt, boxes = synthetic
    det = as_array(boxes)
    scores = np.array([b.score for b in boxes])
    pairs = match_circles(det, gt, 10.0)
    extra = np.setdiff1d(np.arange(len(det)), pairs[:, 0])
    assert scores[pairs[:, 0]].min() > 0.5
    if extra.size:
        assert scores[extra].max() < scores[pairs[:, 0]].min()


def test_fringes_do_not_split_a_large_bright_pi():
    # One big PI with many strong fringes, no noise: exactly one box.
    pis = [(200.0, 160.0, 60.0, 200, 6.0, 0.4)]
    img, gt = synthetic_frame(3, noise=0.0, pis=pis, shape=(320, 400))
    boxes = detect(img)
    assert len(boxes) == 1
    b = boxes[0]
    assert abs(b.x_px - 200.0) < 2 and abs(b.y_px - 160.0) < 2
    assert abs(b.d_px - 120.0) / 120.0 < 0.05


def test_second_pass_finds_dim_pi_under_bright_one():
    # A PI of mean level 2 over noise sigma 3, its disc half covered by a PI 37 times brighter:
    # the first pass alone mostly misses it (2 of 5 draws since the frame is smoothed before
    # the closing, 0 before); with that PI's rim removed, the second pass finds it.
    dim = (280.0, 215.0, 27.0, 4, 7.5, 0.25)
    pis = PIS + [(250.0, 200.0, 27.5, 150, 6.5, 0.1), dim]
    with_pass = without_pass = 0
    for seed in range(5):
        img, gt = synthetic_frame(seed, pis=pis)
        boxes = detect(img)
        with_pass += len(match_circles(as_array(boxes), gt[-1:], 5.0))
        without_pass += len(match_circles(as_array(detect(img, research=None)), gt[-1:], 5.0))
        assert len(match_circles(as_array(boxes), gt, 10.0)) >= len(gt) - 1
    assert with_pass >= 4 and with_pass >= without_pass + 2, (with_pass, without_pass)


def test_uint8_and_float_give_same_boxes():
    img, gt = synthetic_frame(2)
    u8 = np.clip(np.round(img), 0, 255).astype(np.uint8)
    a, b = as_array(detect(u8)), as_array(detect(u8.astype(np.float64)))
    assert a.shape == b.shape and np.allclose(a, b)


def test_flat_frame_gives_no_boxes():
    assert detect(np.full((64, 80), 7, np.uint8)) == []


def test_truncated_pi_dropped_unless_tolerated():
    pis = [(20.0, 120.0, 30.0, 100, 7.0, 0.0), (200.0, 120.0, 30.0, 100, 7.0, 0.0)]
    img, gt = synthetic_frame(4, noise=1.0, pis=pis, shape=(240, 320))
    kept = as_array(detect(img))
    assert len(match_circles(kept, gt[1:], 5.0)) == 1 and len(match_circles(kept, gt[:1], 5.0)) == 0
    both = as_array(detect(img, edge_tolerance=1.0))
    assert len(match_circles(both, gt, 5.0)) == 2


def test_radius_range_from_system():
    class System:
        pixel_pitch = 6.45e-6
        z_range = (3.0e-3, 4.0e-3)

        def d_pi(self, z):
            return 2 * 27.0 * self.pixel_pitch * z / 3.5e-3   # 27 px radius at 3.5 mm

    img, gt = synthetic_frame(0)
    det = as_array(detect(img, System()))
    pairs = match_circles(det, gt, 10.0)
    assert len(pairs) == len(gt)
    with pytest.raises(ValueError, match="d_pi"):
        detect(img, object(), z_range_m=(1e-3, 2e-3))


def test_wide_system_range_keeps_small_and_large_pis():
    # A system whose depth range spans radii 13-40 px: the range is not narrowed to one size,
    # and each size is scored with its own filling and smoothing.
    class System:
        pixel_pitch = 6.45e-6

        def d_pi(self, z):
            return 2 * 40.0 * self.pixel_pitch * z / 6e-3   # 13.3 px at 2 mm, 40 px at 6 mm

    pis = [(100.0, 100.0, 15.0, 100, 4.0, 0.1), (260.0, 120.0, 38.0, 80, 7.0, -0.2),
           (420.0, 110.0, 24.0, 60, 5.5, 0.2)]
    img, gt = synthetic_frame(5, pis=pis, shape=(240, 520))
    det = as_array(detect(img, System(), z_range_m=(2e-3, 6e-3)))
    pairs = match_circles(det, gt, 5.0)
    assert sorted(pairs[:, 1]) == [0, 1, 2]
    d_err = np.abs(det[pairs[:, 0], 2] - gt[pairs[:, 1], 2]) / gt[pairs[:, 1], 2]
    assert d_err.max() < 0.05
    assert len(det) == 3


def test_glare_partner_dropped_with_a_system():
    # One particle's two glare-point discs: same diameter, same row, 0.8 radii apart, the
    # second 6 times dimmer. With a system the detector reports the brighter disc only;
    # without one, both (they could be two particles).
    class System:
        pixel_pitch = 6.45e-6
        z_range = (3.0e-3, 4.0e-3)

        def d_pi(self, z):
            return 2 * 27.0 * self.pixel_pitch * z / 3.5e-3

    pis = [(150.0, 120.0, 27.0, 120, 7.0, 0.0), (171.6, 120.0, 27.0, 20, 7.0, 0.0)]
    img, gt = synthetic_frame(6, noise=1.0, pis=pis, shape=(240, 320))
    alone = as_array(detect(img))
    assert len(match_circles(alone, gt, 4.0)) == 2
    with_system = as_array(detect(img, System()))
    assert len(with_system) == 1 and len(match_circles(with_system, gt[:1], 2.0)) == 1


def _bubble_frame(seed, noise_var):
    """A frame as `ipicl demo` makes it (6 bubbles, 2-5 mm) and each bubble's brightest glare disc."""
    from ipicl import presets, synth
    from ipicl.plots import pi_circles

    system = presets.bubble_tank()
    img, truth = synth.dense_frame(system, n=6, shape=(256, 320), seed=seed, z_range=(2e-3, 5e-3),
                                   noise_var=noise_var, noise_mean=0.05)
    seen = pi_circles(system, truth, img.shape)
    em = truth.emitters(system)
    power = np.abs(em.amplitude) ** 2
    bright = np.array([power[em.group == i].max() for i in range(len(truth))])
    return system, img, seen, bright / bright.max()


def test_demo_bubbles_found_at_their_brightest_glare_disc():
    # Every bubble of a demo frame whose disc lies in the frame and is at least a quarter as
    # bright as the brightest is found within 2 px in centre and diameter (an earlier detector
    # gave diameters 5-20 px small and missed two bubbles); no box is far from every bubble.
    # Seed 14, five such bubbles: the demo's own seed 7 now shows the dimmer glare disc of a
    # bubble whose brighter one the left edge cuts, and that disc is boxed 21 px from it.
    system, img, seen, rel = _bubble_frame(14, 0.01)
    m, n = img.shape
    r = seen[:, 2] / 2
    inside = ((seen[:, 0] >= r) & (seen[:, 1] >= r) & (seen[:, 0] + r <= n - 1)
              & (seen[:, 1] + r <= m - 1))
    want = seen[inside & (rel >= 0.25)]
    assert len(want) == 5
    boxes = detect(img, system, z_range_m=(2e-3, 5e-3))
    det = np.array([[b.x_px, b.y_px, b.d_px] for b in boxes])
    for x, y, d in want:
        err = np.hypot(det[:, 0] - x, det[:, 1] - y)
        k = int(np.argmin(err))
        assert err[k] <= 2.0 and abs(det[k, 2] - d) <= 2.0, (x, y, d, det[k])
    far = np.hypot(det[:, None, 0] - seen[None, :, 0], det[:, None, 1] - seen[None, :, 1]).min(1)
    assert far.max() < 15.0


def test_isolated_bubble_diameter_unbiased():
    # The rim is placed where the intensity is a quarter of the way up the step (the field at
    # half): the diameter matches d_PI to 1.5 px from 30 to 88 px (the steepest drop alone
    # gave 4-7 px small).
    import ipicl
    from ipicl import presets
    from ipicl.plots import pi_circles
    from ipicl.render import render

    system = presets.bubble_tank()
    shape = (224, 224)
    for z in (2e-3, 4e-3, 6e-3):
        x, y = system.from_pixels(112.0, 112.0, z, shape)
        p = ipicl.Particles(np.array([x]), np.array([y]), np.array([z]), np.array([50e-6]))
        img = render(system, p, shape, backend="numpy")
        col, row, d = pi_circles(system, p, shape)[0]
        (box,) = detect(img / img.max(), min_radius_px=0.35 * d, max_radius_px=0.65 * d)
        assert abs(box.d_px - d) < 1.5 and np.hypot(box.x_px - col, box.y_px - row) < 1.0, (z, box)


def test_noisy_bubble_frame_precision_and_recall():
    # At the paper's noise level (variance 0.1 of the frame maximum, clipped) on the demo
    # frames of seeds 9 and 10: at least 8 of the 12 bubbles found, at most 2 false boxes
    # (before: 6 found, 6 false).
    found = n_det = 0
    for seed in (9, 10):
        system, img, seen, rel = _bubble_frame(seed, 0.1)
        boxes = detect(img, system, z_range_m=(2e-3, 5e-3))
        det = as_array(boxes)
        gt = np.c_[seen[:, :2], seen[:, 2] / 2]
        found += len(match_circles(det, gt, 5.0))
        n_det += len(det)
    assert found >= 8 and n_det - found <= 2, (found, n_det)


@pytest.mark.parametrize("bad, kwargs, name", [
    (np.zeros((10, 10, 3)), {}, "2-D"),
    (np.zeros(100), {}, "2-D"),
    (np.zeros((0, 10)), {}, "at least"),
    (np.full((32, 32), np.nan), {}, "finite"),
    (np.zeros((32, 32)), {"min_radius_px": 20, "max_radius_px": 10}, "max_radius_px"),
    (np.zeros((32, 32)), {"min_radius_px": 1}, "min_radius_px"),
    (np.zeros((32, 32)), {"threshold": 1.5}, "threshold"),
    (np.zeros((32, 32)), {"size_spread": 0.0}, "size_spread"),
    (np.zeros((32, 32)), {"false_rate": 0.0}, "false_rate"),
    (np.zeros((32, 32)), {"edge_tolerance": -1}, "edge_tolerance"),
    (np.zeros((32, 32)), {"research": 0.0}, "research"),
    (np.zeros((32, 32)), {"roll": 2.0}, "roll"),
    (np.array([["a"] * 10] * 10), {}, "dtype"),
])
def test_bad_input_raises(bad, kwargs, name):
    with pytest.raises(ValueError, match=name):
        detect(bad, **kwargs)


def test_csv_round_trip(tmp_path):
    boxes = [Box(10.5, 20.25, 61.0), Box(300.0, 7.0, 40.5)]
    p = tmp_path / "d.csv"
    p.write_text("x_px,y_px,d_px\n" + "".join(f"{b.x_px},{b.y_px},{b.d_px}\n" for b in boxes))
    assert boxes_from_csv(p) == boxes
    q = tmp_path / "r.csv"
    q.write_text("x_px, y_px, radius_px, note\n10.5,20.25,30.5,a\n")
    assert boxes_from_csv(q) == [Box(10.5, 20.25, 61.0)]
    # a spreadsheet's byte-order mark before the header
    b = tmp_path / "bom.csv"
    b.write_bytes("x_px,y_px,d_px\r\n10.5,20.25,61\r\n".encode("utf-8-sig"))
    assert boxes_from_csv(b) == [Box(10.5, 20.25, 61.0)]


@pytest.mark.parametrize("text, message", [
    ("", "empty"),
    ("x_px,y_px\n1,2\n", "d_px"),
    ("x_px,y_px,d_px\n1,2,abc\n", "line 2"),
    ("x_px,y_px,radius_px\n1,2,-3\n", "line 2"),
    ("x_px,y_px,d_px\n1,2,3\n4,5\n", "line 3: no d_px value"),
    (b"x_px,y_px,d_px\n1,2,3\n\xff\n", "not UTF-8"),
])
def test_csv_malformed(tmp_path, text, message):
    p = tmp_path / "bad.csv"
    p.write_bytes(text) if isinstance(text, bytes) else p.write_text(text)
    with pytest.raises(ValueError, match=message):
        boxes_from_csv(p)


def test_labelme_round_trip(tmp_path):
    boxes = [Box(100.0, 50.0, 60.0), Box(12.5, 300.25, 10.0)]
    shapes = [{"label": "pi", "shape_type": "circle",
               "points": [[b.x_px, b.y_px], [b.x_px, b.y_px + b.d_px / 2]]} for b in boxes]
    shapes.insert(1, {"label": "x", "shape_type": "rectangle", "points": [[0, 0], [5, 5]]})
    p = tmp_path / "f.json"
    p.write_text(json.dumps({"version": "5.0.1", "shapes": shapes}))
    got = boxes_from_labelme(p)
    assert len(got) == 2
    for g, b in zip(got, boxes):
        assert g.x_px == b.x_px and g.y_px == b.y_px and g.d_px == pytest.approx(b.d_px)


@pytest.mark.parametrize("doc, message", [
    ("{not json", "JSON"),
    (json.dumps({"imagePath": "x.png"}), "shapes"),
    (json.dumps({"shapes": [{"shape_type": "circle", "points": [[1, 2]]}]}), "two points"),
    (json.dumps({"shapes": [{"shape_type": "circle", "points": [[1, 2], [1, 2]]}]}), "radius"),
])
def test_labelme_malformed(tmp_path, doc, message):
    p = tmp_path / "bad.json"
    p.write_text(doc)
    with pytest.raises(ValueError, match=message):
        boxes_from_labelme(p)


def test_fringe_anisotropy_tells_fringes_from_noise():
    # The frame's fringe direction is learned from fringed PIs; a disc of the same fringes
    # scores near 1 along it, a disc of isotropic noise near 0.
    from scipy import ndimage as ndi

    from ipicl.detect import _fringe_anisotropy, _fringe_direction

    pis = [(100.0, 100.0, 27.0, 100, 7.0, 0.3), (250.0, 110.0, 28.0, 80, 6.0, 0.3)]
    img, _ = synthetic_frame(0, noise=0.5, pis=pis, shape=(240, 480))
    img[60:140, 340:420] += np.random.default_rng(1).normal(0.0, 20.0, (80, 80))
    smooth = ndi.gaussian_filter(img, 1.0)
    grad = (ndi.sobel(smooth, 1), ndi.sobel(smooth, 0))
    across = _fringe_direction(grad, [Box(x, y, 2 * r) for x, y, r, *_ in pis])
    assert abs(abs(across[0]) - np.cos(0.3)) < 0.05
    fringed = _fringe_anisotropy(grad, Box(100.0, 100.0, 54.0), across)
    noise = _fringe_anisotropy(grad, Box(380.0, 100.0, 54.0), across)
    assert fringed > 0.8
    assert abs(noise) < 0.2


# Overall F1 measured on the six fj_ipi frames with the default settings is 0.866
# (bench/results/detection.md; 0.848 before the fringe-direction path and the resolved-radius
# rule of the second pass, 0.828 without the second pass); the test allows a small margin
# below it.
REAL_F1_MIN = 0.855


def test_real_frames_f1():
    if not DATA.is_dir() or not sorted(DATA.glob("*.png")):
        pytest.skip(f"fj_ipi frames not found under {DATA} (shared data not checked out)")
    import imageio.v3 as iio

    tp = n_det = n_gt = 0
    for png in sorted(DATA.glob("*.png")):
        gt = as_array(boxes_from_csv(png.with_suffix(".csv")))
        det = as_array(detect(iio.imread(png)))
        tp += len(match_circles(det, gt, 15.0))
        n_det += len(det)
        n_gt += len(gt)
    precision, recall = tp / n_det, tp / n_gt
    f1 = 2 * precision * recall / (precision + recall)
    assert f1 >= REAL_F1_MIN, f"F1 {f1:.3f} (P {precision:.3f}, R {recall:.3f})"


def test_real_frames_fringe_roll():
    """The fj_ipi camera is rolled: every frame's fringes are tilted by the same 6.5-7.6 degrees,
    and one derotation removes the tilt (bench/results/real_frames.md)."""
    if not DATA.is_dir() or not sorted(DATA.glob("*.png")):
        pytest.skip(f"fj_ipi frames not found under {DATA} (shared data not checked out)")
    import imageio.v3 as iio

    from ipicl.detect import fringe_roll
    from ipicl.frames_io import derotate

    img = iio.imread(DATA / "000003.png").astype(float)
    boxes = detect(img)
    angle = np.degrees(fringe_roll(img, boxes))
    assert 6.0 < angle < 8.0
    turned = derotate(img, np.radians(angle))
    assert abs(np.degrees(fringe_roll(turned))) < 0.5


def test_glare_partners_dropped_on_request_without_a_system():
    # a 250 um bubble at 2.5 mm: its two glare discs, 22 px apart on one row, are two circles;
    # ipicl fit detects without a system unless given a depth range, and asks for the drop
    s = presets.bubble_tank()
    shape = (160, 200)
    x, y = s.from_pixels(100.0, 80.0, 2.5e-3, shape)
    img = ipicl.render(s, ipicl.Particles(x, y, 2.5e-3, 250e-6), shape, backend="numpy")
    img = synth.add_noise(img, np.random.default_rng(0), mean=0.05, var=0.001)
    both = detect(img)
    assert len(both) == 2 and abs(both[0].y_px - both[1].y_px) < 2
    (kept,) = detect(img, glare_partners=True)
    assert any((kept.x_px, kept.y_px, kept.d_px) == (b.x_px, b.y_px, b.d_px) for b in both)
    with pytest.raises(ValueError, match="glare_partners"):
        detect(img, glare_partners="yes")


def test_radii_no_kept_pi_can_have_are_not_searched():
    img = np.random.default_rng(0).random((120, 120))
    # 6.8 to 350 px from a depth range of 1-50 mm: capped at 120 / 1.8 px, not minutes of FFTs
    assert detect(img, presets.bubble_tank(), z_range_m=(1e-3, 0.05)) == []
    with pytest.raises(ValueError, match="exceeds the largest a kept PI can have"):
        detect(img, min_radius_px=100, max_radius_px=150)
