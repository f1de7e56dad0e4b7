"""Readers that turn a public dataset's sequence folder into one :class:`DepthSequence`.

A reader knows one dataset's published layout and conventions and converts them, here and only
here, to ours (docs/conventions.md): RGB uint8 frames, z-depth float32 (0 or NaN where invalid), a
3x3 ``K`` with integer pixel centres and ``cam_from_world`` 4x4 poses (x right, y down, z forward).
docs/depth.md lists each layout and where its conventions come from.

``get_reader(name)`` returns a function ``open_sequence(path, intrinsics=None, depth_scale=None)``:
``intrinsics`` is an optional K.txt (3x3, row-major, integer pixel centres) that replaces the
dataset's own; ``depth_scale`` replaces the format's raw-to-depth factor. This module is the
registry; the shared type and helpers the readers use are in :mod:`endomix.labels.readers.common`.
"""

from __future__ import annotations

from endomix.errors import InputError
from endomix.labels.readers.common import UNITY_FLIP, DepthSequence, SequenceReader

__all__ = ["FORMATS", "UNITY_FLIP", "DepthSequence", "SequenceReader", "get_reader"]

FORMATS = ("simcol3d", "c3vd", "endoslam", "generic")


def get_reader(name: str) -> SequenceReader:
    """The ``open_sequence`` function of format ``name`` (one of :data:`FORMATS`)."""
    if name == "simcol3d":
        from endomix.labels.readers.simcol3d import open_sequence
    elif name == "c3vd":
        from endomix.labels.readers.c3vd import open_sequence
    elif name == "endoslam":
        from endomix.labels.readers.endoslam import open_sequence
    elif name == "generic":
        from endomix.labels.readers.generic import open_sequence
    else:
        raise InputError(f"unknown depth format {name!r}; use one of: {', '.join(FORMATS)}")
    return open_sequence
