"""Optical systems as TOML files (SI units, the unit in every key's name).

Example (``ipicl/data/systems/bubble_tank.toml``)::

    wavelength_m = 5.32e-07
    focal_length_m = 0.105            # or [f_x, f_y] for an astigmatic lens
    aperture_diameter_m = 0.02625
    sensor_distance_m = 0.2118
    pixel_pitch_m = 6.45e-06
    sensor_shape_px = [1040, 1392]    # rows, cols
    n_medium = 1.333
    scattering_angle_deg = 99.0       # or scattering_angle_rad, where degrees do not round-trip
    relative_index = 0.75018754688672
    polarisation = "perpendicular"

    [[layers]]                        # from the particle's medium towards the lens
    name = "glass"
    thickness_m = 0.004
    n = 1.5
"""

import math
import sys
from pathlib import Path

from .optics import Layer, OpticalSystem

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python < 3.11 only
    import tomli as tomllib

__all__ = ["load_system", "save_system", "dumps_system"]

_KEYS = {
    "wavelength_m": "wavelength",
    "focal_length_m": "focal_length",
    "aperture_diameter_m": "aperture_diameter",
    "sensor_distance_m": "sensor_distance",
    "pixel_pitch_m": "pixel_pitch",
    "sensor_shape_px": "sensor_shape",
    "n_medium": "n_medium",
    "relative_index": "relative_index",
    "polarisation": "polarisation",
}


def load_system(path):
    """Read an :class:`~ipicl.optics.OpticalSystem` from a TOML file.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    OpticalSystem

    Raises
    ------
    ValueError
        Unreadable file, unknown or missing keys, or values the system rejects (the message names
        the file and the key).

    Examples
    --------
    >>> from importlib import resources
    >>> s = load_system(resources.files("ipicl") / "data" / "systems" / "bubble_tank.toml")
    >>> round(s.focal_depth * 1e3, 1)
    117.9
    """
    path = Path(str(path))
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ValueError(f"system file {path}: cannot be read ({exc})") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"system file {path}: not UTF-8 text ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"system file {path}: not valid TOML ({exc})") from None
    known = set(_KEYS) | set(_ANGLE_KEYS) | {"layers", "comment"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"system file {path}: unknown key(s) {unknown}; allowed: {sorted(known)}")
    kwargs = {}
    for key, field in _KEYS.items():
        if key in data:
            kwargs[field] = data[key]
    missing = [k for k in ("wavelength_m", "focal_length_m", "aperture_diameter_m", "sensor_distance_m",
                           "pixel_pitch_m", "sensor_shape_px") if k not in data]
    if missing:
        raise ValueError(f"system file {path}: missing key(s) {missing}")
    angle = [k for k in _ANGLE_KEYS if k in data]
    if len(angle) > 1:
        raise ValueError(f"system file {path}: give one of {list(_ANGLE_KEYS)}, not both")
    for key in angle:
        value = data[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"system file {path}: {key} must be a number, got {value!r}")
        kwargs["scattering_angle"] = math.radians(value) if key == "scattering_angle_deg" else float(value)
    entries = data.get("layers", [])
    if not isinstance(entries, list):
        raise ValueError(f"system file {path}: layers must be an array of tables ([[layers]]), got {entries!r}")
    layers = []
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict) or set(entry) - {"name", "thickness_m", "n"} or "thickness_m" not in entry \
                or "n" not in entry:
            raise ValueError(f"system file {path}: layers[{i}] needs thickness_m and n (and optionally name)")
        try:
            layers.append(Layer(entry["thickness_m"], entry["n"], entry.get("name", "")))
        except (ValueError, TypeError) as exc:
            raise ValueError(f"system file {path}: layers[{i}]: {exc}") from None
    kwargs["layers"] = tuple(layers)
    if isinstance(kwargs.get("focal_length"), list):
        kwargs["focal_length"] = tuple(kwargs["focal_length"])
    try:
        return OpticalSystem(**kwargs)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"system file {path}: {exc}") from None


#: Keys of the scattering angle: degrees, written wherever they round-trip, else radians.
_ANGLE_KEYS = ("scattering_angle_deg", "scattering_angle_rad")


def _angle_entry(rad):
    """(key, value) of the scattering angle ``rad`` that :func:`load_system` reads back exactly:
    degrees where one of the floats nearest ``degrees(rad)`` converts back to ``rad`` (not every
    float of radians is the image of one of degrees), radians otherwise."""
    deg = lo = hi = math.degrees(rad)
    near = [deg]
    for _ in range(3):
        lo, hi = math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf)
        near += [lo, hi]
    for cand in near:
        if math.radians(cand) == rad:
            return "scattering_angle_deg", cand
    return "scattering_angle_rad", rad


def _value(v):
    if isinstance(v, str):
        # a TOML basic string: backslash, quote and control characters escaped
        return '"' + "".join(c if c >= " " and c not in '"\\\x7f' else f"\\u{ord(c):04x}" for c in v) + '"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    return repr(float(v))


def dumps_system(system, comment=None):
    """TOML text of a system (round-trips exactly through :func:`load_system`)."""
    lines = []
    if comment:
        lines += [f"# {line}" for line in comment.splitlines()]
    f = system.focal_length
    values = {
        "wavelength_m": system.wavelength,
        "focal_length_m": f if isinstance(f, tuple) else float(f),
        "aperture_diameter_m": system.aperture_diameter,
        "sensor_distance_m": system.sensor_distance,
        "pixel_pitch_m": system.pixel_pitch,
        "sensor_shape_px": list(system.sensor_shape),
        "n_medium": system.n_medium,
        "scattering_angle": system.scattering_angle,
        "relative_index": system.relative_index,
        "polarisation": system.polarisation,
    }
    for k, v in values.items():
        if k == "scattering_angle":
            k, v = _angle_entry(v)
        lines.append(f"{k} = {_value(v)}")
    for layer in system.layers:
        lines += ["", "[[layers]]", f"name = {_value(layer.name)}", f"thickness_m = {_value(layer.thickness)}",
                  f"n = {_value(layer.n)}"]
    return "\n".join(lines) + "\n"


def save_system(system, path, comment=None):
    """Write a system to a TOML file (see :func:`dumps_system`)."""
    Path(path).write_text(dumps_system(system, comment))
