"""SfM labels: seed matches (LoFTR, SIFT, EndoMatcher) -> COLMAP -> back-projected correspondences.

Modules: ``config`` (SfmConfig and its sub-configs, one per stage), ``seed`` (the seed matcher, its
device, the seed stage), ``seed_cache``, ``pairs`` (pair graph), ``colmap`` (every pycolmap call),
``intrinsics`` (K from the FOV, trusting and recording the camera, the focal check),
``shared_camera`` (one camera per video), ``labels`` (visibility, occlusion, RANSAC), ``refine`` and
``complete`` (track refinement and completion), ``pipeline`` (one clip), ``build`` (the dataset build).
The seed matchers (SIFT, LightGlue, LoFTR, their registry, settings and cache) are in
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
