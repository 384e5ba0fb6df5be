"""Camera focal length from an image file's EXIF, for images that arrive without a calibration.

In order: FocalLength (mm) with FocalPlaneXResolution (the sensor's pixel pitch, scaled to the
image's present width when it was downscaled), else FocalLengthIn35mmFilm by the 36 mm frame
width (fx = focal35 / 36 mm x width; off by the aspect-ratio crop, 5% on a DJI FC300S at 16:9).
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Tuple

_EXIF_IFD = 0x8769
_FOCAL_MM, _FOCAL_35MM = 0x920A, 0xA405
_PLANE_X_RES, _PLANE_UNIT, _PIXEL_X_DIM = 0xA20E, 0xA210, 0xA002
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}  # EXIF FocalPlaneResolutionUnit -> mm
FILM_WIDTH_MM = 36.0


def focal_px_from_exif(path: Path | str, width_px: int) -> Tuple[Optional[float], str]:
    """Return (fx in pixels or None, which EXIF tags gave it) for an image ``width_px`` wide."""
    try:
        from PIL import Image
        with Image.open(path) as im:
            exif = im.getexif().get_ifd(_EXIF_IFD)
            orig_w = int(exif.get(_PIXEL_X_DIM) or im.size[0])
    except Exception as e:  # noqa: BLE001 - no EXIF is an answer, not an error
        return None, f'no EXIF ({type(e).__name__})'
    focal_mm, res, unit = exif.get(_FOCAL_MM), exif.get(_PLANE_X_RES), exif.get(_PLANE_UNIT)
    try:
        if focal_mm and res and unit in _UNIT_MM and float(res) > 0:
            px_per_mm = float(res) / _UNIT_MM[unit]
            return (float(focal_mm) * px_per_mm * width_px / max(orig_w, 1),
                    'EXIF FocalLength + FocalPlaneXResolution')
        f35 = exif.get(_FOCAL_35MM)
        if f35 and float(f35) > 0:
            return float(f35) / FILM_WIDTH_MM * width_px, 'EXIF FocalLengthIn35mmFilm'
    except (TypeError, ValueError, ZeroDivisionError):
        pass
    return None, 'no focal length in EXIF'
