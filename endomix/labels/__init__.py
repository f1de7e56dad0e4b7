"""Label generation: correspondences between two frames, from four kinds of source.

Modules and subpackages, one label type or job each:

- ``synthetic``: random homography pairs (optionally elastic) from real frames (``build-synthetic``);
- ``sources``: the source frames of synthetic pairs (clip and image folders, images, videos);
- ``depth``: exact dense correspondences from ground-truth depth and poses (``build-depth``);
- ``readers/``: public datasets' sequence folders as one ``DepthSequence`` (registry in ``__init__``,
  shared helpers in ``common``; C3VD, EndoSLAM, SimCol3D and the generic layout);
- ``sfm/``: SfM labels, seed matches -> COLMAP -> back-projected correspondences (``build-sfm``);
- ``mix``: every source of a mix file built with its recipe (``build-mix``).
"""
