"""Camera calibration: the ``calib.txt`` format, EXIF focal lengths and the focal-length guess.

A calibration file holds whitespace-separated numbers ``fx fy cx cy [k1 k2 p1 p2 [k3 [k4 k5 k6]]]``
(pixels, for the images as stored, OpenCV distortion order); the numbers may span lines and ``#``
starts a comment.
"""

from __future__ import annotations

import dataclasses

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from lgu_recon.errors import InputError

CALIB_FILE_NAME = "calib.txt"
"""The calibration file looked up in an input's folders."""

CALIB_VALUE_COUNTS = (4, 8, 9, 12)
"""Allowed number of values in a calibration file: fx fy cx cy plus 0, 4, 5 or 8 distortion."""

GUESSED_FOCAL_FACTOR = 1.2
"""Focal length assumed without any calibration, as a multiple of the longer image side."""

EXIF_IFD_TAG = 0x8769
"""EXIF tag of the Exif sub-IFD, which holds the camera settings."""

FOCAL_35MM_TAG = 41989
"""EXIF tag ``FocalLengthIn35mmFilm``: focal length (mm) of the equivalent 36x24 mm camera."""

FULL_FRAME_WIDTH_MM = 36.0
"""Width of a 35 mm full-frame sensor: the long side that the 35 mm-equivalent focal refers to."""


@dataclass(frozen=True)
class Calibration:
    """Pinhole intrinsics plus OpenCV distortion of the original (input) images.

    ``dist`` is in OpenCV order ``k1 k2 p1 p2 [k3 [k4 k5 k6]]`` (empty: no distortion).
    ``source`` says where the values came from, for the user; ``guessed`` is True when nothing was
    given or found and the focal length is an assumption; ``exif``: the focal came from the
    image's EXIF (a nominal value, not a calibration); ``estimated``: the camera is an estimate
    of lgu-recon's own first pass over the images, to be refined by the next.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = ()
    source: str = ""
    guessed: bool = False
    exif: bool = False
    estimated: bool = False

    @property
    def nominal(self) -> bool:
        """Whether the focal is a guess, EXIF's nominal value or a first pass's estimate rather
        than a calibration."""
        return self.guessed or self.exif or self.estimated

    def with_focal_scale(self, sx: float, sy: float, source: str) -> Calibration:
        """The same camera with ``fx, fy`` times ``sx, sy`` (principal point and distortion kept),
        its ``source`` now ``source``, no longer guessed."""
        return dataclasses.replace(self, fx=self.fx * sx, fy=self.fy * sy, source=source,
                                   guessed=False, exif=False)

    def matrix(self) -> np.ndarray:
        """The camera matrix K, ``(3, 3) float64``."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @property
    def has_distortion(self) -> bool:
        """True when any distortion coefficient is non-zero."""
        return any(k != 0.0 for k in self.dist)


def parse_calib_numbers(text: str, path: Path) -> list[float]:
    """The numbers of a calibration file's text, ``#`` comments removed.

    ``path`` only names the file in the :class:`InputError` raised for a non-numeric token.
    """
    values = []
    for line_number, line in enumerate(text.splitlines(), start=1):
        for token in line.split("#", 1)[0].split():
            try:
                values.append(float(token))
            except ValueError:
                raise InputError(
                    f"calibration file {path} line {line_number}: {token!r} is not a number; "
                    "write fx fy cx cy [k1 k2 p1 p2 [k3 [k4 k5 k6]]] as plain numbers"
                ) from None
    return values


def calibration_from_values(values: list[float], path: Path, source: str) -> Calibration:
    """Check the numbers of a calibration file and build its :class:`Calibration`.

    Raises :class:`InputError` naming ``path`` for a wrong count, non-finite values or fx/fy <= 0.
    """
    if len(values) not in CALIB_VALUE_COUNTS:
        raise InputError(
            f"calibration file {path}: expected 4, 8, 9 or 12 numbers "
            f"(fx fy cx cy [k1 k2 p1 p2 [k3 [k4 k5 k6]]]), found {len(values)}"
        )
    if not all(math.isfinite(v) for v in values):
        raise InputError(f"calibration file {path}: contains nan or inf; write finite numbers")
    fx, fy, cx, cy = values[:4]
    if fx <= 0 or fy <= 0:
        raise InputError(
            f"calibration file {path}: focal lengths must be positive, found fx={fx:g} fy={fy:g}; "
            "the file starts with fx fy cx cy in pixels"
        )
    return Calibration(fx=fx, fy=fy, cx=cx, cy=cy, dist=tuple(values[4:]), source=source)


def read_calib(path: Path, source: str | None = None) -> Calibration:
    """Read a calibration file ``fx fy cx cy [k1 k2 p1 p2 [k3 [k4 k5 k6]]]``.

    ``source`` defaults to ``"<file name> (<path>)"``.  Raises :class:`InputError` naming the file
    when it is missing, unreadable or malformed.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"calibration file {path} not found; check the path") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read calibration file {path} ({exc}); pass a text file") from None
    values = parse_calib_numbers(text, path)
    return calibration_from_values(values, path, source or f"{path.name} ({path})")


def guess_calibration(width: int, height: int, exif_focal_35mm: float | None) -> Calibration:
    """Intrinsics for a ``width`` x ``height`` image without a calibration file.

    With a 35 mm-equivalent focal ``f35`` (mm) the focal is ``f35 / 36 * max(W, H)`` pixels;
    without it the focal is assumed to be ``1.2 * max(W, H)`` and ``guessed`` is True.
    The principal point is the image centre ``((W - 1) / 2, (H - 1) / 2)``; no distortion.
    """
    long_side = max(width, height)
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    if exif_focal_35mm is not None:
        focal = exif_focal_35mm / FULL_FRAME_WIDTH_MM * long_side
        source = (
            f"EXIF 35mm-equivalent focal {exif_focal_35mm:g} mm: "
            f"{exif_focal_35mm:g}/36*max(W, H) = {focal:.1f} px"
        )
        return Calibration(fx=focal, fy=focal, cx=cx, cy=cy, source=source, exif=True)
    focal = GUESSED_FOCAL_FACTOR * long_side
    source = f"guessed: {GUESSED_FOCAL_FACTOR:g}*max(W, H) = {focal:.1f} px"
    return Calibration(fx=focal, fy=focal, cx=cx, cy=cy, source=source, guessed=True)


def exif_focal_35mm(path: Path) -> float | None:
    """The EXIF ``FocalLengthIn35mmFilm`` of an image file in mm; None when absent or unreadable."""
    try:
        with Image.open(path) as image:
            exif = image.getexif()
            value = exif.get_ifd(EXIF_IFD_TAG).get(FOCAL_35MM_TAG, exif.get(FOCAL_35MM_TAG))
    except (OSError, ValueError, SyntaxError):
        return None
    try:
        focal = float(value)
    except (TypeError, ValueError):
        return None
    return focal if math.isfinite(focal) and focal > 0 else None


def find_calibration(
    calib: Path | None, calib_dirs: list[Path], first_image: Path | None, size: tuple[int, int]
) -> Calibration:
    """The calibration of images of size ``(H, W)``.

    Order: the ``calib`` argument (``--calib``), ``calib.txt`` in the first of ``calib_dirs`` that
    has one, the EXIF 35 mm-equivalent focal of ``first_image``, the 1.2*max(W, H) guess.
    """
    if calib is not None:
        return read_calib(Path(calib), source=f"--calib {calib}")
    for folder in calib_dirs:
        candidate = folder / CALIB_FILE_NAME
        if candidate.is_file():
            return read_calib(candidate)
    focal_35mm = exif_focal_35mm(first_image) if first_image is not None else None
    height, width = size
    return guess_calibration(width, height, focal_35mm)


def calibration_warnings(
    calibration: Calibration, size: tuple[int, int], calib_dirs: list[Path]
) -> list[str]:
    """User-visible warnings about ``calibration`` for images of size ``(H, W)``."""
    height, width = size
    warnings = []
    if calibration.guessed:
        where = f" or put {CALIB_FILE_NAME} in {calib_dirs[0]}" if calib_dirs else ""
        warnings.append(
            f"no calibration found: assumed focal 1.2*max(W, H) = {calibration.fx:.1f} px; "
            f"pass --calib FILE (fx fy cx cy [k1 k2 p1 p2 [k3]]){where}"
        )
    if not (0 <= calibration.cx < width and 0 <= calibration.cy < height):
        warnings.append(
            f"calibration {calibration.source}: principal point ({calibration.cx:.1f}, "
            f"{calibration.cy:.1f}) lies outside the {width}x{height} images; "
            "is it for another image size?"
        )
    return warnings
