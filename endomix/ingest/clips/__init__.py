"""Cut raw videos and image sequences into fixed-length clips at a fixed frame rate, with FOV masks.

The on-disk layout is the "Clips" section of docs/layouts.md; the method is in docs/clips.md.

Each input is read twice: a timing pass collects every frame's timestamp and a sample of frames for
the field-of-view mask, then a writing pass converts only the frames the clips use. Clips are written
to ``OUT/.tmp-<clip_id>/`` and renamed when complete, so a clip folder that exists is complete; the
index ``clips.json`` is written last, atomically. Re-running the same command skips complete clips.

Modules: ``config`` (:class:`ClipConfig`, the output size); ``layout`` (reading the layout:
:class:`Clip`, :func:`load_clip`, :func:`find_clips`); ``inputs`` (expanding and naming the inputs);
``timing`` (the timing pass and the resampling plan); ``write`` (the writing pass); ``report``
(:class:`ClipReport`); ``make`` (:func:`make_clips`); ``raw`` (:func:`clips_from_raw`: a labelling
command's raw inputs clipped first). This package re-exports their public names.
"""

from endomix.ingest.clips.config import ClipConfig, output_size, parse_size
from endomix.ingest.clips.inputs import expand_inputs
from endomix.ingest.clips.layout import CLIP_SCHEMA, CLIPS_SCHEMA, SCHEMA_VERSION, Clip, find_clips, load_clip
from endomix.ingest.clips.make import make_clips
from endomix.ingest.clips.raw import clips_from_raw
from endomix.ingest.clips.report import ClipReport
from endomix.ingest.clips.timing import ANALYSIS_LONG_SIDE, resample_plan

__all__ = [
    "ANALYSIS_LONG_SIDE",
    "CLIPS_SCHEMA",
    "CLIP_SCHEMA",
    "Clip",
    "ClipConfig",
    "ClipReport",
    "SCHEMA_VERSION",
    "clips_from_raw",
    "expand_inputs",
    "find_clips",
    "load_clip",
    "make_clips",
    "output_size",
    "parse_size",
    "resample_plan",
]
