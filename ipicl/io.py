"""Reading and writing what ipicl exchanges with users: particle tables and pictures."""

import csv
from pathlib import Path

import numpy as np

__all__ = ["read_table", "write_table", "save_png"]


def read_table(path, required):
    """Read a CSV table with a header into a dict of float64 columns.

    Parameters
    ----------
    path : str or Path
    required : sequence of str
        Column names that must be present.

    Returns
    -------
    dict of str to ndarray of shape (N,)

    Examples
    --------
    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "t.csv")
    >>> write_table(p, {"x": [1.0], "y": [2.0]})
    >>> read_table(p, ["x"])["x"]
    array([1.])
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"table {path} does not exist")
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        if reader.fieldnames is None:
            raise ValueError(f"table {path} is empty: a header row with {list(required)} is required")
        missing = [c for c in required if c not in reader.fieldnames]
        if missing:
            raise ValueError(f"table {path} lacks column(s) {missing}; it has {reader.fieldnames}")
        rows = list(reader)
    out = {}
    for name in reader.fieldnames:
        try:
            out[name] = np.array([float(r[name]) for r in rows], dtype=np.float64)
        except (TypeError, ValueError):
            if name in required:
                raise ValueError(f"table {path}: column {name!r} must hold numbers") from None
    return out


def write_table(path, columns):
    """Write equal-length columns to a CSV file with a header (full float precision)."""
    names = list(columns)
    data = [np.atleast_1d(np.asarray(columns[n])) for n in names]
    if len({d.size for d in data}) > 1:
        raise ValueError("all columns must have the same length")
    with Path(path).open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for row in zip(*data):
            w.writerow([repr(float(v)) if np.issubdtype(type(v), np.floating) else v for v in row])


def save_png(path, image, gamma=0.5):
    """Save an image as an 8-bit PNG, scaled to its maximum, with a display gamma.

    Parameters
    ----------
    path : str or Path
    image : ndarray of shape (M, N)
        Non-negative values (e.g. intensity).
    gamma : float
        Display exponent (0.5 shows intensity as amplitude).
    """
    import skimage.io

    img = np.asarray(image, dtype=np.float64)
    top = img.max() if img.size and np.isfinite(img).all() else 0.0
    scaled = (img / top) ** gamma if top > 0 else np.zeros_like(img)
    skimage.io.imsave(str(path), np.round(255 * np.clip(scaled, 0, 1)).astype(np.uint8), check_contrast=False)
