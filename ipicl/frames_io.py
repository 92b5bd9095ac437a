"""Reading camera frames: 8/16-bit TIFF, PNG, BMP (and ``.npy`` arrays written by ``ipicl render``).

Frames are returned as float64 grey images in the camera's own units (counts): no scaling, no
gamma. The inverse problem fits a gain and an offset, so the units do not matter, but a display
gamma would: write frames for fitting linearly (16-bit TIFF, or the ``.npy`` beside a rendered
PNG), never a gamma-encoded PNG made for viewing.
"""

import contextlib
import logging
import threading
import warnings
from pathlib import Path

import numpy as np

from ._saturation import saturation_level

__all__ = ["read_frame", "FrameWarning", "frame_paths", "derotate", "derotated_pixels", "derotated_boxes", "original_pixels",
           "turned_shape", "FRAME_SUFFIXES"]

#: File name endings taken as frames when a folder is given (case-insensitive).
FRAME_SUFFIXES = (".tif", ".tiff", ".png", ".bmp", ".npy")


class FrameWarning(UserWarning):
    """A frame was read, but its reader reported a problem with the file (e.g. a bad TIFF tag)."""


# ITU-R BT.709 luma weights, as skimage.color.rgb2gray: colour cameras' raw RGB is linear.
_LUMA = np.array([0.2125, 0.7154, 0.0721])


class _Collect(logging.Handler):
    """Keeps the messages this thread logs (a Dask worker reads frames in several threads)."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.thread = threading.get_ident()
        self.messages = []

    def emit(self, record):
        if record.thread == self.thread:
            self.messages.append(record.getMessage())


@contextlib.contextmanager
def _reader_messages():
    """The messages tifffile logs meanwhile, as a list: they say why a file is bad, and without a
    handler of the user's own logging would print them bare on stderr."""
    log = logging.getLogger("tifffile")
    collect = _Collect()
    log.addHandler(collect)
    try:
        yield collect.messages
    finally:
        log.removeHandler(collect)


def _read_raw(path):
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return np.load(path, allow_pickle=False)
    if suffix in (".tif", ".tiff"):
        import tifffile

        return tifffile.imread(path)
    if suffix in (".png", ".bmp"):
        # Pillow directly: imageio would offer a broken file to each of its plugins in turn
        from PIL import Image

        with Image.open(path) as im:
            im.load()
            if im.mode == "LA":
                im = im.getchannel("L")
            elif im.mode not in ("L", "I", "I;16", "I;16B", "F", "RGB", "RGBA"):
                im = im.convert("RGB")  # palette, 1-bit and the like
            return np.asarray(im)
    import imageio.v3 as iio

    return iio.imread(path)


def read_frame(path):
    """Read one camera frame as a float64 grey image.

    Parameters
    ----------
    path : str or Path
        TIFF (8, 16 or 32 bit, one page), PNG, BMP, or a 2-D ``.npy`` array. RGB(A) images are
        turned to grey by the BT.709 luminance of their RGB channels (alpha is ignored).

    Returns
    -------
    ndarray of shape (M, N), float64
        Pixel values in the file's own units (no scaling).

    Raises
    ------
    ValueError
        If the file is missing, empty, not an image, holds several pages or frames, is smaller
        than 8 x 8 pixels, or holds non-finite values; the message names the file and gives
        what the reader logged about it.

    Warns
    -----
    FrameWarning
        Where the reader logged a problem with a file it read nonetheless (tifffile's messages,
        which would otherwise go to stderr bare).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> import numpy as np, tifffile
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "frame.tif"
    >>> tifffile.imwrite(p, np.full((16, 20), 4000, dtype=np.uint16))
    >>> img = read_frame(p)
    >>> img.shape, img.dtype, float(img[0, 0])
    ((16, 20), dtype('float64'), 4000.0)
    """
    img, told = _read_frame(path)
    for text in told:
        warnings.warn(f"frame {path}: {text}", FrameWarning, stacklevel=2)
    return img


def _read_frame(path):
    """:func:`read_frame`'s image, and the reader's messages about the file (list of str)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"frame {path}: no such file")
    if path.stat().st_size == 0:
        raise ValueError(f"frame {path}: the file is empty")
    with _reader_messages() as told:
        try:
            raw = np.asarray(_read_raw(path))
        except Exception as exc:  # every reader has its own exceptions: all mean "not an image we read"
            why = "; ".join([f"{type(exc).__name__}: {exc}", *told])
            raise ValueError(f"frame {path}: cannot be read as an image ({why})") from None
    if raw.size == 0:
        raise ValueError(f"frame {path}: cannot be read as an image ({'; '.join(told) or 'no pixel data'})")
    if raw.ndim == 3 and raw.shape[-1] in (3, 4):
        if raw.dtype.kind not in "biuf":
            raise ValueError(f"frame {path}: pixel type {raw.dtype} is not a number")
        raw = raw[..., :3].astype(np.float64) @ _LUMA
    elif raw.ndim == 3 and raw.shape[-1] == 1:
        raw = raw[..., 0]
    if raw.ndim != 2:
        raise ValueError(f"frame {path}: expected one grey or RGB image, got an array of shape {raw.shape} "
                         "(several pages or frames? write one frame per file)")
    if raw.dtype.kind not in "biuf":
        raise ValueError(f"frame {path}: pixel type {raw.dtype} is not a number")
    if min(raw.shape) < 8:
        raise ValueError(f"frame {path}: {raw.shape[0]} x {raw.shape[1]} pixels is too small (at least 8 x 8)")
    img = raw.astype(np.float64)
    if not np.all(np.isfinite(img)):
        raise ValueError(f"frame {path}: holds NaN or infinite pixels")
    return img, list(told)


def frame_paths(items):
    """Expand files and folders into the list of frame files, in the order given.

    Parameters
    ----------
    items : sequence of str or Path
        Frame files (taken as they are, whatever their ending, even when missing: reading them
        reports it) and folders (their files ending in one of :data:`FRAME_SUFFIXES`, sorted by
        name; not recursive).

    Returns
    -------
    list of Path

    Raises
    ------
    ValueError
        If ``items`` is empty or a folder holds no frame file.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> for name in ("b.png", "a.tif", "notes.txt"):
    ...     _ = (d / name).write_bytes(b"x")
    >>> [p.name for p in frame_paths([d])]
    ['a.tif', 'b.png']
    """
    items = [items] if isinstance(items, (str, Path)) else list(items)
    if not items:
        raise ValueError("paths must name at least one frame file or folder")
    out = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in FRAME_SUFFIXES)
            if not found:
                raise ValueError(f"paths: folder {p} holds no frame file ({', '.join(FRAME_SUFFIXES)})")
            out.extend(found)
        else:
            out.append(p)
    return out


def _roll_matrix(angle):
    """(row, col) matrix taking a vector of the derotated frame to the original frame."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, s], [-s, c]])


def _centre(shape):
    return (np.asarray(shape[:2], dtype=float) - 1.0) / 2.0


def turned_shape(shape, angle, expand=False):
    """Shape of the frame :func:`derotate` makes from a frame of ``shape``.

    Parameters
    ----------
    shape : (int, int)
        The original frame's shape (rows, cols).
    angle : float
        The turn (rad), in [-pi/2, pi/2].
    expand : bool
        As given to :func:`derotate`: hold the whole turned frame (no recorded pixel lost);
        otherwise the shape is ``shape``.

    Returns
    -------
    (int, int)

    Examples
    --------
    >>> turned_shape((100, 200), np.pi / 2, expand=True)
    (200, 100)
    """
    rows, cols = (int(v) for v in shape[:2])
    angle = _check_angle(angle)
    if not expand or angle == 0.0:
        return rows, cols
    c, s = abs(np.cos(angle)), abs(np.sin(angle))
    # 1e-9: a right angle's cos is 6e-17, not 0
    return (int(np.ceil(rows * c + cols * s - 1e-9)), int(np.ceil(cols * c + rows * s - 1e-9)))


def derotate(image, angle, expand=False, saturation=None):
    """The frame turned about its centre so that a direction at ``angle`` becomes the +x axis.

    The forward model puts the scattering plane along the pixel rows (fringes along the
    columns). A camera rolled about its optical axis records the fringes tilted; turning the
    frame by the roll (:func:`ipicl.detect.fringe_roll` measures it) brings them back. Cubic
    spline interpolation; the corners that come from outside the frame take its median (its
    background), not a replicated edge, which would draw streaks.

    With ``saturation``, the camera's clipped pixels stay clipped: a pixel of the turned frame
    whose nearest recorded pixel was at or above the level is set to the level, and the
    spline's overshoot is cut there, so the fit's saturation mask (``FitSettings.saturation``)
    finds the same plateaus after the turn. Without it the interpolation rounds their borders
    to values below the level, which the fit would then take as unclipped.

    Parameters
    ----------
    image : ndarray of shape (M, N)
        Frame (any units).
    angle : float
        Angle (rad) of the original frame's direction that becomes +x (along the rows), measured
        from +x towards +y (down the rows); in [-pi/2, pi/2].
    expand : bool
        Enlarge the frame to hold all of the turned one (:func:`turned_shape`), so that no PI
        near a corner is cut off; the centre, the optical axis, stays the centre.
    saturation : float or None
        The camera's saturation level (the frame's units), as given to the fit; None: the
        frame is interpolated as it is.

    Returns
    -------
    ndarray of shape (M, N), or ``turned_shape`` with ``expand``, float64

    Raises
    ------
    ValueError
        If ``image`` is not 2-D, ``angle`` is not finite and in [-pi/2, pi/2], or
        ``saturation`` is not a finite number.

    Examples
    --------
    >>> import numpy as np
    >>> img = np.zeros((41, 41)); img[20, 30] = 1.0     # 10 px right of the centre
    >>> out = derotate(img, np.pi / 2)                  # the +y direction becomes +x
    >>> [int(v) for v in np.unravel_index(np.argmax(out), out.shape)]   # now 10 px above it
    [10, 20]
    """
    from scipy import ndimage as ndi

    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2:
        raise ValueError(f"image must be 2-D, got shape {img.shape}")
    angle = _check_angle(angle)
    if saturation is not None:
        saturation = saturation_level(saturation)
    if angle == 0.0:
        return img.copy()
    mat = _roll_matrix(angle)
    out_shape = turned_shape(img.shape, angle, expand)
    offset = _centre(img.shape) - mat @ _centre(out_shape)
    out = ndi.affine_transform(img, mat, offset=offset, output_shape=out_shape, order=3, mode="constant",
                               cval=float(np.median(img)))
    if saturation is not None:
        clipped = ndi.affine_transform((img >= saturation).astype(np.uint8), mat, offset=offset,
                                       output_shape=out_shape, order=0, mode="constant", cval=0)
        out = np.minimum(out, saturation)
        out[clipped.astype(bool)] = saturation
    return out


def _check_angle(angle, name="angle"):
    """``angle`` as a float; ValueError naming ``name`` unless finite and in [-pi/2, pi/2] rad."""
    try:
        angle = float(angle)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an angle in [-pi/2, pi/2] rad, got {angle!r}") from None
    if not (np.isfinite(angle) and abs(angle) <= np.pi / 2):
        raise ValueError(f"{name} must be finite and in [-pi/2, pi/2] rad, got {angle!r}")
    return angle


def derotated_pixels(col, row, angle, shape, expand=False):
    """Pixel coordinates in the frame made by :func:`derotate` of points (col, row) of the original.

    Parameters
    ----------
    col, row : array_like
        Column and row (pixels) in the original frame.
    angle : float
        The angle given to :func:`derotate` (rad).
    shape : (int, int)
        The original frame's shape (rows, cols).
    expand : bool
        As given to :func:`derotate`.

    Returns
    -------
    (ndarray, ndarray)
        Column and row in the derotated frame.

    Raises
    ------
    ValueError
        If ``angle`` is not finite or outside [-pi/2, pi/2].

    Examples
    --------
    >>> c, r = derotated_pixels(30.0, 20.0, np.pi / 2, (41, 41))
    >>> round(float(c), 6), round(float(r), 6)
    (20.0, 10.0)
    """
    return _turn(col, row, _roll_matrix(_check_angle(angle)).T, shape, turned_shape(shape, angle, expand))


def derotated_boxes(boxes, angle, shape, expand=False):
    """The boxes of a frame of ``shape``, moved into the frame :func:`derotate` makes of it.

    Parameters
    ----------
    boxes : sequence of Box
        Boxes in the original frame's pixels (their diameters do not change).
    angle, shape, expand
        As for :func:`derotated_pixels`.

    Returns
    -------
    list of Box

    Examples
    --------
    >>> from ipicl import Box
    >>> (b,) = derotated_boxes([Box(30.0, 20.0, 8.0)], np.pi / 2, (41, 41))
    >>> round(b.x_px, 6), round(b.y_px, 6), b.d_px
    (20.0, 10.0, 8.0)
    """
    import dataclasses

    boxes = list(boxes)
    cols, rows = derotated_pixels([b.x_px for b in boxes], [b.y_px for b in boxes], angle, shape, expand)
    return [dataclasses.replace(b, x_px=float(c), y_px=float(r)) for b, c, r in zip(boxes, cols, rows)]


def original_pixels(col, row, angle, shape, expand=False):
    """Pixel coordinates in the original frame of points (col, row) of the derotated one.

    The inverse of :func:`derotated_pixels`.

    Parameters
    ----------
    col, row : array_like
        Column and row (pixels) in the derotated frame.
    angle, shape, expand
        As for :func:`derotated_pixels` (``shape`` is the original frame's); the same
        ValueError for a bad angle.

    Returns
    -------
    (ndarray, ndarray)
        Column and row in the original frame.

    Examples
    --------
    >>> c, r = original_pixels(20.0, 10.0, np.pi / 2, (41, 41))
    >>> round(float(c), 6), round(float(r), 6)
    (30.0, 20.0)
    """
    return _turn(col, row, _roll_matrix(_check_angle(angle)), turned_shape(shape, angle, expand), shape)


def _turn(col, row, mat, shape_from, shape_to):
    """(col, row) of a frame of ``shape_from`` moved by the (row, col) matrix ``mat`` about its
    centre, into a frame of ``shape_to`` with the same centre."""
    p = np.stack([np.asarray(row, dtype=float), np.asarray(col, dtype=float)])
    lead = (2,) + (1,) * (p.ndim - 1)
    q = np.tensordot(mat, p - _centre(shape_from).reshape(lead), axes=1) + _centre(shape_to).reshape(lead)
    return q[1], q[0]
