"""The field-of-view range of the focal prior (``--fov-deg MIN:MAX``): parsed and checked.

Its own module, below both the config (which validates ``fov_deg``) and :mod:`~endomix.labels.sfm.intrinsics`
(which uses it with the COLMAP adapter), so that config -> intrinsics -> colmap -> config is no cycle.
"""

from __future__ import annotations

from endomix.errors import InputError

DEFAULT_FOV_DEG = (60.0, 170.0)


def parse_fov_range(text: str | tuple[float, float] | list[float]) -> tuple[float, float]:
    """``"MIN:MAX"`` (degrees) or a pair to a validated (min, max) tuple."""
    if isinstance(text, str):
        parts = text.split(":")
        try:
            vals = tuple(float(p) for p in parts)
        except ValueError:
            vals = ()
        if len(vals) != 2:
            raise InputError(f"--fov-deg must be MIN:MAX in degrees (e.g. 60:170), got {text!r}")
    else:
        vals = tuple(float(v) for v in text)
    if len(vals) != 2 or not 0 < vals[0] < vals[1] < 180:
        raise InputError(f"field-of-view range must be 0 < MIN < MAX < 180 degrees, got {text!r}")
    return (vals[0], vals[1])
