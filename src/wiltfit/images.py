"""Loading photographs and scans as RGB arrays, and the argument checks every module shares.

Everything downstream takes images as ``(H, W, 3)`` uint8 **RGB** arrays with pixel
``(u, v) = (column, row)``, v growing downward. :func:`load_image` is the one door in: it reads a
file (any format Pillow knows), applies the EXIF orientation, converts to RGB, and rejects what is
not a usable image (not an image, truncated, too small, or a header claiming so many pixels that
decoding would exhaust memory) with a :class:`~wiltfit.WiltfitError` naming the file.

The checks of user input that more than one module makes live here, once: :func:`check_mask`
(a silhouette), :func:`check_pixel`, :func:`finite_vector`, :func:`check_positive`,
:func:`check_points`, :func:`check_int` and :func:`check_number`. Each raises a :class:`~wiltfit.WiltfitError` that
names the parameter and what it got.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
from jaxtyping import UInt8

from ._errors import WiltfitError

__all__ = ["load_image", "MAX_PIXELS", "MIN_SIDE"]

#: Largest pixel count :func:`load_image` decodes by default (100 megapixels, ~300 MB as RGB).
MAX_PIXELS = 100_000_000
#: Smallest width and height accepted, px. A 1×1 "image" is a placeholder, not a photo.
MIN_SIDE = 2


def _as_rgb_array(a: np.ndarray, what: str) -> np.ndarray:
    """Validate an array (ndim, then shape, then dtype) and return it as (H, W, 3) uint8."""
    if a.ndim not in (2, 3):
        raise WiltfitError(f"{what} must be a (H, W) or (H, W, 3) array; got ndim {a.ndim}")
    if a.ndim == 3 and a.shape[2] not in (3, 4):
        raise WiltfitError(f"{what} must have 3 (RGB) or 4 (RGBA) channels; got shape {a.shape}")
    if a.shape[0] < MIN_SIDE or a.shape[1] < MIN_SIDE:
        raise WiltfitError(
            f"{what} is {a.shape[1]}x{a.shape[0]} px; at least {MIN_SIDE}x{MIN_SIDE} is needed"
        )
    if a.dtype == np.uint8:
        out = a
    elif a.dtype.kind == "f":
        if not np.all(np.isfinite(a)) or a.min() < 0.0 or a.max() > 1.0:
            raise WiltfitError(
                f"{what}: a floating-point image must hold finite values in [0, 1]; "
                f"got range {np.nanmin(a):.3g}..{np.nanmax(a):.3g}"
            )
        out = np.round(a * 255.0).astype(np.uint8)
    else:
        raise WiltfitError(f"{what} must have dtype uint8 (or float in [0, 1]); got {a.dtype}")
    if out.ndim == 2:
        out = np.repeat(out[:, :, None], 3, axis=2)
    elif out.shape[2] == 4:
        out = out[:, :, :3]
    return np.ascontiguousarray(out)


def load_image(
    image, *, max_pixels: int = MAX_PIXELS
) -> UInt8[np.ndarray, "H W 3"]:
    """Read an image file (or take an array) and return it as RGB.

    Parameters
    ----------
    image : str, os.PathLike, numpy.ndarray or PIL.Image.Image
        A path to an image file (JPEG, PNG, TIFF, … anything Pillow reads), or an image already in
        memory: ``(H, W)`` grey or ``(H, W, 3|4)`` RGB(A), uint8, or float in [0, 1]. Arrays are
        taken to be RGB already (convert OpenCV's BGR first).
    max_pixels : int, optional
        Refuse files whose header claims more pixels than this, before anything is decoded
        (protects against decompression bombs). Default 100 megapixels.

    Returns
    -------
    (H, W, 3) uint8
        RGB, with the EXIF orientation applied (so the array shows the scene as the camera's
        viewer did). Pixel ``(u, v) = (column, row)``, v grows downward. Alpha is dropped.

    Raises
    ------
    WiltfitError
        The file is missing, not an image, truncated or corrupt, smaller than 2×2 px, or larger
        than ``max_pixels``; or the array has the wrong ndim, shape or dtype. The message names
        the file and the problem.

    Examples
    --------
    >>> import numpy as np
    >>> load_image(np.zeros((4, 5), np.uint8)).shape
    (4, 5, 3)
    """
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - pillow is a dependency
        Image = None
    if isinstance(image, np.ndarray):
        return _as_rgb_array(image, "image array")
    if Image is not None and isinstance(image, Image.Image):
        return _from_pil(image, "image", max_pixels)
    if not isinstance(image, (str, os.PathLike)):
        raise WiltfitError(
            f"image must be a file path, a numpy array or a PIL image; got {type(image).__name__}"
        )
    path = Path(image)
    if not path.exists():
        raise WiltfitError(f"image file {str(path)!r} does not exist")
    if path.is_dir():
        raise WiltfitError(f"image file {str(path)!r} is a directory, not an image")
    with warnings.catch_warnings():
        # We apply our own pixel cap below; Pillow's own bomb warning would otherwise be an error
        # under strict warning filters and its error fires only at twice its limit.
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        try:
            im = Image.open(path)
        except Image.DecompressionBombError as e:
            raise WiltfitError(
                f"image file {str(path)!r} claims more pixels than can be decoded safely ({e}); "
                "refusing to decode it"
            ) from None
        except (OSError, SyntaxError, ValueError) as e:
            raise WiltfitError(f"image file {str(path)!r} is not a readable image ({e})") from None
        with im:
            return _from_pil(im, f"image file {str(path)!r}", max_pixels)


def _from_pil(im, what: str, max_pixels: int) -> np.ndarray:
    from PIL import Image, ImageOps

    w, h = im.size  # from the header; nothing decoded yet
    if w * h > max_pixels:
        raise WiltfitError(
            f"{what} claims {w}x{h} px ({w * h:,} pixels), more than the limit of "
            f"{max_pixels:,}; refusing to decode it (pass max_pixels= to raise the limit)"
        )
    if w < MIN_SIDE or h < MIN_SIDE:
        raise WiltfitError(f"{what} is {w}x{h} px; at least {MIN_SIDE}x{MIN_SIDE} is needed")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        try:
            im.load()
            im = ImageOps.exif_transpose(im)
        except Image.DecompressionBombError as e:
            raise WiltfitError(f"{what} is too large to decode safely: {e}") from None
        except (OSError, SyntaxError, ValueError, EOFError) as e:
            raise WiltfitError(f"{what} is truncated or corrupt ({e})") from None
    if im.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
        a = np.asarray(im, dtype=np.float64)
        hi = a.max() if a.size and a.max() > 0 else 1.0
        a = np.clip(a / hi, 0.0, 1.0)
        return _as_rgb_array(a, what)
    if im.mode in ("RGBA", "LA", "PA") or (im.mode == "P" and "transparency" in im.info):
        # Transparent pixels become white, like paper behind a scan.
        rgba = im.convert("RGBA")
        bg = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
        im = Image.alpha_composite(bg, rgba)
    a = np.asarray(im.convert("RGB"), dtype=np.uint8)
    return _as_rgb_array(a, what)


def finite_vector(p, name: str, n: int, what: str) -> np.ndarray:
    """``p`` as a float64 vector of ``n`` finite numbers, else a :class:`WiltfitError` saying
    that ``name`` must be ``what`` (e.g. ``"a pixel (u, v)"``)."""
    a = np.asarray(p)
    if a.ndim != 1:
        raise WiltfitError(f"{name} must be {what}; got ndim {a.ndim}")
    if a.shape != (n,):
        raise WiltfitError(f"{name} must be {what}; got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
        raise WiltfitError(f"{name} must be {what} of finite numbers; got {p!r}")
    return a.astype(np.float64)


def check_points(p, name: str, *, min_count: int = 0, unit: str = "") -> np.ndarray:
    """``p`` as a float64 ``(k, 2)`` array of finite numbers with ``k >= min_count``, else a
    :class:`WiltfitError` naming ``name`` (and the ``unit`` of the points, e.g. ``"cm"``).
    Checked in order: ndim, shape, dtype, values."""
    what = f"an array of points (k, 2) in {unit}" if unit else "an array of points (k, 2)"
    a = np.asarray(p)
    if a.ndim != 2:
        raise WiltfitError(f"{name} must be {what}; got ndim {a.ndim}")
    if a.shape[1] != 2 or a.shape[0] < min_count:
        more = f" with k >= {min_count}" if min_count else ""
        raise WiltfitError(f"{name} must have shape (k, 2){more}; got {a.shape}")
    if not np.issubdtype(a.dtype, np.number):
        raise WiltfitError(f"{name} must hold numbers; got dtype {a.dtype}")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise WiltfitError(f"{name} must be finite")
    return a


def check_pixel(p, name: str, shape: tuple[int, int], *, what: str = "image", index: bool = False) -> np.ndarray:
    """Validate a pixel ``(u, v)`` = (column, row) in an image of ``shape`` ``(H, W)``.

    With ``index=True`` it must address a pixel (``0 <= u < W``, ``0 <= v < H``, e.g. a seed to
    look up); otherwise it may lie anywhere on the image, up to its outer pixel edges
    (``-0.5 <= u <= W - 0.5``), as a sub-pixel landmark does. Returns it as float64.

    Raises
    ------
    WiltfitError
        Naming ``name`` when ``p`` is not two finite numbers or lies outside the ``what``.
    """
    h, w = int(shape[0]), int(shape[1])
    a = finite_vector(p, name, 2, "a pixel (u, v)")
    u, v = a
    inside = (0 <= u < w and 0 <= v < h) if index else (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5)
    if not inside:
        raise WiltfitError(f"{name} ({u:g}, {v:g}) lies outside the {w}x{h} {what}")
    return a


def check_int(value, name: str, lo: int) -> int:
    """``value`` as an int of at least ``lo`` (a bool is no integer), else a
    :class:`WiltfitError` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise WiltfitError(f"{name} must be an integer; got {value!r}")
    if value < lo:
        raise WiltfitError(f"{name} must be >= {lo}; got {value}")
    return int(value)


def check_number(value, name: str, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False) -> float:
    """``value`` as a finite float in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``; either bound
    may be ``None``), else a :class:`WiltfitError` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise WiltfitError(f"{name} must be a number; got {value!r}")
    v = float(value)
    if not np.isfinite(v):
        raise WiltfitError(f"{name} must be finite; got {v}")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        op = ">" if lo_open else ">="
        raise WiltfitError(f"{name} must be {op} {lo}; got {v}")
    if hi is not None and v > hi:
        raise WiltfitError(f"{name} must be <= {hi}; got {v}")
    return v


def check_positive(x, name: str, unit: str = "") -> float:
    """``x`` as a positive finite float, else a :class:`WiltfitError` naming ``name`` (and the
    ``unit`` it is in, e.g. ``"cm"``)."""
    what = f"a positive number ({unit})" if unit else "a positive number"
    try:
        f = float(x)
    except (TypeError, ValueError):
        raise WiltfitError(f"{name} must be {what}; got {x!r}") from None
    if not np.isfinite(f) or f <= 0:
        raise WiltfitError(f"{name} must be {what}; got {x!r}")
    return f


def check_mask(mask, name: str = "mask", *, min_pixels: int = 1, min_size: int = 1, integers: bool = False) -> np.ndarray:
    """Validate a silhouette: an ``(H, W)`` bool array of at least ``min_size`` px a side with
    at least ``min_pixels`` pixels on. Checked in that order (ndim, shape, dtype, content).
    With ``integers``, 0/1 integer arrays are accepted too (and returned as bool).

    Raises
    ------
    WiltfitError
        Naming ``name`` and what it got.
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise WiltfitError(f"{name} must have shape (H, W); got ndim {m.ndim}")
    if m.shape[0] < min_size or m.shape[1] < min_size:
        raise WiltfitError(f"{name} must be at least {min_size}x{min_size} px; got {m.shape}")
    if m.dtype != bool:
        if not (integers and m.dtype.kind in "iu" and np.all((m == 0) | (m == 1))):
            what = "a bool array (or 0/1 integers)" if integers else "a bool array"
            raise WiltfitError(f"{name} must be {what}; got dtype {m.dtype}")
        m = m.astype(bool)
    n = int(m.sum())
    if n < min_pixels:
        if n == 0:
            raise WiltfitError(f"{name} is empty: it holds no silhouette (no leaf was found)")
        raise WiltfitError(f"{name} must contain a silhouette (>= {min_pixels} px); it has {n}")
    return m
