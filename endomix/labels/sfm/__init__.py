"""SfM labels: seed matches (LoFTR, SIFT, EndoMatcher) -> COLMAP -> back-projected correspondences.

Modules: ``config`` (SfmConfig), ``pairs`` (pair graph), ``intrinsics`` (K from the FOV),
``shared_camera``, ``colmap`` (every pycolmap call), ``labels`` (visibility, occlusion, RANSAC),
``refine`` and ``complete`` (track refinement and completion), ``build`` (per-clip pipeline and dataset
build). The seed matchers (SIFT, LightGlue, LoFTR, their registry and cache) are in
:mod:`endomix.features`. See docs/sfm.md.
"""

from endomix.labels.sfm.config import SfmConfig

__all__ = ["SfmConfig", "build_sfm", "reconstruct_clip"]


def __getattr__(name: str):
    # Lazy: importing the package must not pull in pycolmap, torch or kornia.
    if name in ("build_sfm", "reconstruct_clip"):
        from endomix.labels.sfm import build

        return getattr(build, name)
    raise AttributeError(name)
