"""How the fringe direction varies over a real frame, against the forward model's.

Per PI of score >= 0.5, the direction across its fringes from its own spectrum
(``ipicl.detect.fringe_roll(frame, [box], method="spectrum")``); per fj_ipi frame and pooled, the
least-squares plane angle = a0 + ax (col - c0) + ay (row - r0) about the frame's centre (both read
and fitted as ``ipicl.detect.fringe_roll_field`` does), its
standard errors, and the spread of the angles about the plane and about their mean. The same
reading of PIs rendered with the fj_ipi system file over the frame (a 3 x 3 grid, +-400 px), and
the geometric estimate of the rotation: a line of sight eps off the scattering plane (the plane
of the illumination and the optical axis) turns the glare points' separation, and with it the
fringes, by eps cot(theta) on the image; eps per pixel is pitch / sensor distance, so the
rotation is cot(theta) pitch / b per row.

Run from the repository root::

    PYTHONPATH=. python bench/roll_field.py [--data ../shared/data/fj_ipi] [--out bench/results/roll_field.md]
"""

import argparse
import datetime
import math
import sys
from pathlib import Path

import numpy as np

import ipicl
from ipicl.detect import _angle_plane, _pi_angles, detect, fringe_roll
from ipicl.frames_io import read_frame
from ipicl.systemfile import load_system

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import _host  # noqa: E402

SYSTEM = ROOT / "ipicl" / "data" / "systems" / "fj_ipi.toml"


def pi_angles(image, min_score=0.5):
    """(K, 3): angle (deg), column and row (px) of each detected PI with 3 fringes or more, as
    ``fringe_roll_field`` reads them."""
    v = _pi_angles(image, detect(image), min_score)
    v[:, 0] = np.degrees(v[:, 0])
    return v


def plane(v, centre):
    """``fringe_roll_field``'s least-squares plane of the angles v[:, 0] over (col, row) about
    ``centre`` (col, row): coefficients (a0, ax, ay), their standard errors, the residual and
    total standard deviations."""
    coef, se, resid = _angle_plane(v, centre)
    return coef, se, float(resid.std()), float(v[:, 0].std())


def model_angles(system, z=0.027, d=120e-6, offsets=(-400, 0, 400)):
    """Spectral fringe angle (deg) of single PIs rendered at offsets (px) from the frame's centre."""
    shape = tuple(system.sensor_shape)
    out = []
    for dr in offsets:
        for dc in offsets:
            x, y = system.from_pixels(shape[1] / 2 - 0.5 + dc, shape[0] / 2 - 0.5 + dr, z, shape)
            p = ipicl.Particles(float(x), float(y), z, d)
            col, row = system.to_pixels(p.x, p.y, p.z, shape)
            d_px = system.d_pi(z) / system.pixel_pitch
            n = int(1.4 * d_px) | 1
            r0, c0 = int(row[0]) - n // 2, int(col[0]) - n // 2
            img = np.zeros(shape)
            img[r0:r0 + n, c0:c0 + n] = ipicl.render(system, p, shape, window=(r0, c0, n, n), backend="numpy")
            a = fringe_roll(img, [ipicl.Box(float(col[0]), float(row[0]), d_px)], method="spectrum")
            out.append((dc, dr, math.degrees(a)))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "fj_ipi")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "roll_field.md")
    args = ap.parse_args(argv)
    frames = sorted(args.data.glob("*.png"))
    if not frames:
        raise SystemExit(f"no frames (*.png) in {args.data}")
    system = load_system(SYSTEM)
    lines = [
        "# Fringe direction over the frame: fj_ipi frames against the forward model",
        "",
        f"- Date: {datetime.datetime.now().isoformat(timespec='seconds')}",
        f"- CPU: {_host.cpu_name()}; numpy {np.__version__}",
        f"- Command: `{_host.command('roll_field.py', sys.argv[1:] if argv is None else argv)}`",
        "- Per PI (detector score >= 0.5, at least 3 fringes across it): the direction across its fringes "
        "from its own spectrum, `fringe_roll(frame, [box], method='spectrum')`, in degrees from +x towards +y. "
        "Plane: angle = a0 + ax (col - c0) + ay (row - r0), (c0, r0) the frame's centre; +- one standard error.",
        "",
        "| frame | PIs | a0 (deg) | ax (deg / 1000 px) | ay (deg / 1000 px) | rows spanned | sd about the plane (deg) | sd about the mean (deg) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    pooled = []
    for f in frames:
        image = read_frame(f)
        v = pi_angles(image)
        centre = ((image.shape[1] - 1) / 2, (image.shape[0] - 1) / 2)
        if len(v) < 4:
            lines.append(f"| {f.stem} | {len(v)} | too few PIs | | | | | |")
            continue
        pooled.append(np.c_[v[:, 0], v[:, 1] - centre[0], v[:, 2] - centre[1]])
        c, e, rs, ts = plane(v, centre)
        lines.append(f"| {f.stem} | {len(v)} | {c[0]:.2f} +- {e[0]:.2f} | {1e3 * c[1]:+.2f} +- {1e3 * e[1]:.2f} | "
                     f"{1e3 * c[2]:+.2f} +- {1e3 * e[2]:.2f} | {v[:, 2].min():.0f}-{v[:, 2].max():.0f} | {rs:.2f} | {ts:.2f} |")
    if pooled:
        v = np.concatenate(pooled)
        c, e, rs, ts = plane(v, (0.0, 0.0))
        lines.append(f"| **all** | {len(v)} | {c[0]:.2f} +- {e[0]:.2f} | {1e3 * c[1]:+.2f} +- {1e3 * e[1]:.2f} | "
                     f"{1e3 * c[2]:+.2f} +- {1e3 * e[2]:.2f} | | {rs:.2f} | {ts:.2f} |")
    model = model_angles(system)
    theta = system.scattering_angle
    geo = math.degrees(system.pixel_pitch / system.sensor_distance / math.tan(theta)) * 1e3
    lines += [
        "",
        f"## The forward model ({SYSTEM.relative_to(ROOT)})",
        "",
        "Single 120 um droplets at z = 27 mm rendered at offsets from the frame's centre, read the same way:",
        "",
        "| col offset (px) | row offset (px) | angle (deg) |",
        "|---|---|---|",
    ] + [f"| {dc:+d} | {dr:+d} | {a:+.3f} |" for dc, dr, a in model] + [
        "",
        "The model's scattering plane lies along the rows for every particle, so its fringes keep one "
        "direction over the frame. Geometric estimate of the rotation a line of sight off that plane "
        f"gives, cot(theta) pitch / b per row: {geo:+.2f} deg / 1000 px for the system file's assumed "
        f"pitch {system.pixel_pitch * 1e6:.1f} um, sensor distance {system.sensor_distance * 1e3:.0f} mm "
        f"and theta {math.degrees(theta):.0f} deg (sign by this estimate's axes, not checked against the frames').",
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
