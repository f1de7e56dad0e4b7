"""Ground-truth transfer of source points, for scoring matches (docs/evaluation.md, "Ground truth").

A :class:`PairTruth` says, for any source point of a pair, where it truly lands in the target
image, or that this cannot be told (the point is *unscorable*). Three kinds, by what the data holds:

- ``homography`` (synthetic shards): ``x_t = H x_s``; unscorable where it lands outside the target
  FOV (or at infinity). Exact.
- ``depth`` (simulator output, SimCol3D and other depth sequences): the source point is lifted
  with its interpolated z-depth and projected into the target with the relative pose, then checked
  as ``build-depth`` checks its labels (:mod:`endomix.labels.depth`): unscorable without a
  consistent depth at the source, outside the target image or FOV, behind the camera, or occluded
  (relative depth disagreement >= ``rel_threshold``). Exact up to depth interpolation.
- ``labels`` (SfM and depth shards): the labelled correspondences define a field ``x_s -> x_t``,
  interpolated piecewise-linearly on the Delaunay triangulation of the labelled source points. A
  point is scorable only inside a triangle whose longest edge is at most ``max_edge`` original
  pixels (so the field is not stretched across unlabelled regions or occlusions).

Each also gives the pose (``K_s``, ``K_t``, ``T_ts``) where the data holds one, for pose AUC,
and ``frame_gap`` (target index minus source index in the original sequence, None for synthetic
pairs) for the gap buckets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endomix.geometry import inside_mask, project_h


@dataclass
class PairTruth:
    """Where source points of one pair truly go (see the module docstring).

    ``kind`` is ``homography``, ``depth`` or ``labels``; ``size_s``/``size_t`` are (width, height) of
    the original images; ``mask_s``/``mask_t`` their FOV masks. Only the fields of the kind are set.
    """

    kind: str
    mask_s: np.ndarray
    mask_t: np.ndarray
    H: np.ndarray | None = None
    depth_s: np.ndarray | None = None
    depth_t: np.ndarray | None = None
    corr: np.ndarray | None = None  # labelled (M, 4) x_s, y_s, x_t, y_t
    K_s: np.ndarray | None = None
    K_t: np.ndarray | None = None
    T_ts: np.ndarray | None = None  # target camera from source camera
    frame_gap: int | None = None
    max_edge: float = 32.0  # labels: longest Delaunay edge (original px) the field is trusted over
    rel_threshold: float = 0.02  # depth: occlusion check, as build-depth
    neighbour_threshold: float = 0.1
    _tri: object = None

    @property
    def has_pose(self) -> bool:
        """Whether intrinsics and the relative pose are known (pose AUC can be scored)."""
        return self.K_s is not None and self.K_t is not None and self.T_ts is not None

    def transfer(self, xy_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True target (N, 2) of source points (N, 2) and whether each is scorable (N,) bool."""
        xy = np.asarray(xy_s, np.float64).reshape(-1, 2)
        if self.kind == "homography":
            out, ok = self._homography(xy)
        elif self.kind == "depth":
            out, ok = self._depth(xy)
        elif self.kind == "labels":
            out, ok = self._labels(xy)
        else:
            raise ValueError(f"unknown ground-truth kind {self.kind!r}")
        ok &= inside_mask(self.mask_s, xy)
        out[~ok] = np.nan
        return out, ok

    def _homography(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = project_h(np.asarray(self.H, np.float64), xy)
        ok = np.isfinite(out).all(axis=1)
        ok[ok] = inside_mask(self.mask_t, out[ok])
        return out, ok

    def _depth(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from endomix.labels.depth import reproject, sample_depth_checked, target_checks

        z = sample_depth_checked(self.depth_s, xy, self.neighbour_threshold)
        good = np.isfinite(z) & (z > 0)
        out = np.full((len(xy), 2), np.nan)
        ok = np.zeros(len(xy), bool)
        if good.any():
            xt, zt = reproject(xy[good], z[good], self.K_s, self.K_t, self.T_ts)
            keep, _ = target_checks(xt, zt, self.depth_t, self.mask_t, self.rel_threshold,
                                    self.neighbour_threshold)
            out[good] = xt
            ok[good] = keep
        return out, ok

    def _labels(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from scipy.spatial import Delaunay, QhullError

        c = np.asarray(self.corr, np.float64)
        out = np.full((len(xy), 2), np.nan)
        ok = np.zeros(len(xy), bool)
        if len(c) < 3:
            return out, ok
        if self._tri is None:
            try:
                tri = Delaunay(c[:, :2])
            except QhullError:  # all labels on a line: no field to interpolate
                self._tri = False
                return out, ok
            v = c[tri.simplices, :2]  # (T, 3, 2)
            edges = np.linalg.norm(v - np.roll(v, 1, axis=1), axis=2).max(axis=1)
            self._tri = (tri, edges <= self.max_edge)
        if self._tri is False:
            return out, ok
        tri, trusted = self._tri
        simplex = tri.find_simplex(xy)
        inside = simplex >= 0
        inside[inside] = trusted[simplex[inside]]
        if inside.any():
            s = simplex[inside]
            T = tri.transform[s]  # (n, 3, 2): barycentric coordinates from the affine map
            b = np.einsum("nij,nj->ni", T[:, :2], xy[inside] - T[:, 2])
            bary = np.concatenate([b, 1.0 - b.sum(axis=1, keepdims=True)], axis=1)
            tgt = c[tri.simplices[s], 2:]  # (n, 3, 2)
            out[inside] = np.einsum("ni,nij->nj", bary, tgt)
            ok[inside] = True
        return out, ok

    def label_points(self, max_points: int, grid_step: float) -> np.ndarray:
        """Labelled correspondences (M, 4) for PCK: the shard's labels where there are any, else the true
        transfer of an even grid of source FOV points (``grid_step`` original px), at most
        ``max_points`` (an even subset; 0 = all)."""
        if self.corr is not None:  # a shard's own labels, as training validation uses them
            c = np.asarray(self.corr, np.float32)
        else:
            xy = shared_grid(self.mask_s, grid_step)
            xt, ok = self.transfer(xy)
            c = np.concatenate([xy[ok], xt[ok]], axis=1).astype(np.float32)
        if max_points and len(c) > max_points:
            c = c[np.unique(np.linspace(0, len(c) - 1, max_points).round().astype(np.int64))]
        return c


def shared_grid(mask: np.ndarray, step: float) -> np.ndarray:
    """Points (N, 2) of a regular grid of ``step`` px (offset step / 2) inside ``mask``."""
    h, w = mask.shape
    xs = np.arange(step / 2.0, w - 0.5, step)
    ys = np.arange(step / 2.0, h - 0.5, step)
    gx, gy = np.meshgrid(xs, ys)
    xy = np.stack([gx.ravel(), gy.ravel()], axis=1)
    return xy[inside_mask(mask, xy)]
