"""Correspondence labels by back-projecting a sparse reconstruction into pairs of registered frames.

For a pair (s, t) of registered frames at most ``max_gap`` apart (stored once, s < t, the earlier
frame as the source) a 3D point becomes a correspondence when it is

1. in front of both cameras and projects inside both images and both (eroded) FOV masks;
2. *visible in s*: observed (in its track) in some frame within ``s +- visibility_window``, and
   (``require_target_visibility``, the default) likewise near t: a point seen only near s has its
   depth fixed by small forward baselines, and its projection into a distant t drifts (on the
   simulator: median 2.6 px against 0.7 px at a gap of 20 frames, 192 px images);
3. *not occluded* in t, nor in s: the frame's sparse z-buffer (every point observed within
   ``+- occlusion.window`` of the frame, projected into it) holds fewer than ``occlusion.min_count``
   points within ``occlusion.radius_px`` pixels (at 384 px, scaled with the clip's larger side:
   :func:`occlusion_radius`) that are nearer by more than ``occlusion.margin``
   (relative z-depth). One is enough by default since track completion made the z-buffer dense
   and photometrically checked; counting 2 or more keeps one badly triangulated point from hiding a
   whole neighbourhood (the default before, and in pipelines/sfm_fast.toml);
4. an inlier of a strict fundamental-matrix RANSAC (``ransac_px`` <= 1 px, seeded) on the pair,
   run on the undistorted (pinhole) projections, where the epipolar model is exact for every camera
   model;
5. *locally consistent*: its target ``x_t`` lies within ``affine_check_px`` of where the affine map
   fitted (least squares) to its ``affine_check_k`` nearest labels of the pair (by ``x_s``, itself
   left out) sends ``x_s``. A point with a wrong depth keeps its ``x_s`` but slides along the
   epipolar line in t, so the F-matrix test cannot see it; its neighbours on the same smooth surface
   can (on the simulator these points are most of the labels beyond 3 px, see docs/sfm.md).

Pairs left with fewer than ``min_corr_per_pair`` correspondences are dropped and counted.

The stored coordinates are the points' projections through the full camera model, distortion
included (COLMAP's own projection, :func:`endomix.labels.sfm.colmap.project`), so they are in the
pixels of the stored (distorted) frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from endomix.geometry import inside_mask, project, ransac_inliers, transform
from endomix.labels.sfm import colmap
from endomix.labels.sfm.colmap import SparseModel
from endomix.labels.sfm.config import LabelConfig
from endomix.labels.sfm.pairs import label_pairs
from endomix.shards.format import OBSERVED_SOURCE, OBSERVED_TARGET


def project_with_distortion(points_cam: np.ndarray, K: np.ndarray, model: str,
                            dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (N,3) to distorted pixels (N,2) and z-depths (N,), through COLMAP's model."""
    return colmap.project(points_cam, model, K, dist)


def observed_near(track_point: np.ndarray, track_frames: np.ndarray, n_points: int, frame_id: int,
                  window: int) -> np.ndarray:
    """(P,) bool: the point's track has an observation within ``frame_id +- window``."""
    near = np.abs(track_frames - frame_id) <= window
    out = np.zeros(n_points, bool)
    out[track_point[near]] = True
    return out


def occluded(cand_xy: np.ndarray, cand_z: np.ndarray, buf_xy: np.ndarray, buf_z: np.ndarray,
             radius_px: float, margin: float, min_count: int) -> np.ndarray:
    """(N,) bool: at least ``min_count`` buffer points within ``radius_px`` are nearer by > ``margin``.

    A buffer point occludes a candidate when ``buf_z * (1 + margin) < cand_z``: it lies in front of
    the candidate along (nearly) the same ray, by more than the reconstruction's depth noise.
    """
    out = np.zeros(len(cand_xy), bool)
    if len(cand_xy) == 0 or len(buf_xy) < max(1, min_count):
        return out
    tc, tb = cKDTree(cand_xy), cKDTree(buf_xy)
    pairs = tc.sparse_distance_matrix(tb, radius_px, output_type="ndarray")
    if len(pairs) == 0:
        return out
    i, j = pairs["i"], pairs["j"]
    front = buf_z[j] * (1.0 + margin) < cand_z[i]
    counts = np.bincount(i[front], minlength=len(cand_xy))
    return counts >= min_count


@dataclass
class FrameView:
    """All points of the model seen from one registered frame."""

    xy: np.ndarray       # (P,2) distorted pixels
    xy_pin: np.ndarray   # (P,2) undistorted (pinhole) pixels
    z: np.ndarray        # (P,)
    usable: np.ndarray   # (P,) in front, inside the image and eroded FOV, not occluded
    visible: np.ndarray  # (P,) observed within +- visibility_window


@dataclass
class LabelResult:
    """Labelled pairs (indices into ``model.frame_ids``), their correspondences and figures."""

    pairs: np.ndarray
    correspondences: list[np.ndarray]
    stats: dict = field(default_factory=dict)
    point_ids: list[np.ndarray] = field(default_factory=list)  # the 3D point behind each correspondence
    quality: list[dict[str, np.ndarray]] = field(default_factory=list)  # per pair (shards' corr_quality)


def point_quality(model: SparseModel) -> dict[str, np.ndarray]:
    """Per 3D point: track length, triangulation angle (degrees), COLMAP's mean reprojection error.

    The triangulation angle is the largest angle between the rays from the observing cameras'
    centres to the point (what COLMAP's ``filter_min_tri_angle`` tests): small for points seen only
    over a short forward baseline, whose depth is poorly fixed.
    """
    n = len(model.points3D)
    tl = np.diff(model.track_offsets).astype(np.int32)
    R = model.cam_from_world[:, :3, :3]
    centres = -np.einsum("nji,nj->ni", R, model.cam_from_world[:, :3, 3])
    idx = np.searchsorted(model.frame_ids, model.track_frames)
    rays = model.points3D[model.track_point] - centres[idx]
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)
    ang = np.zeros(n)
    o = model.track_offsets
    # Elementwise products, not BLAS (u @ u.T): its rounding depends on the thread count, and the
    # angle of two nearly parallel rays (arccos near 1) would change bytes between executors. The
    # widest pair's angle is taken with atan2(|u x v|, u . v), exact for small angles too. Tracks
    # of one length are done together (the same arithmetic, point by point).
    for length in np.unique(tl[tl > 1]):
        every = np.flatnonzero(tl == length)
        for pts in np.array_split(every, -(-len(every) * length * length // 2**20)):  # <= 1 M products
            ang[pts] = _widest_angles(rays, o[pts], int(length))
    return {"track_length": tl, "tri_angle_deg": ang.astype(np.float32),
            "point_error_px": np.asarray(model.point_errors, np.float32)}


def _widest_angles(rays: np.ndarray, starts: np.ndarray, length: int) -> np.ndarray:
    """The widest angle (degrees) between the ``length`` rays of each track starting at ``starts``."""
    u = rays[starts[:, None] + np.arange(length)]  # (points, length, 3)
    dots = (u[:, :, None, :] * u[:, None, :, :]).sum(axis=3).reshape(len(starts), -1)
    i, j = np.divmod(np.argmin(dots, axis=1), length)
    r = np.arange(len(starts))
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(u[r, i], u[r, j]), axis=1), dots[r, i * length + j]))


def observed_in(model: SparseModel, point_ids: np.ndarray, frame_id: int) -> np.ndarray:
    """(N,) bool: point ``point_ids[i]`` has a keypoint in clip frame ``frame_id`` (not just a projection)."""
    return ~np.isnan(observed_xy(model, point_ids, frame_id)[:, 0])


def track_index(model: SparseModel) -> tuple[int, np.ndarray, np.ndarray]:
    """The observations sorted by (point, frame): ``(stride, sorted keys, order)`` for :func:`observed_xy`.

    Built once per model (labelling asks for two frames of every labelled pair).
    """
    f = int(model.track_frames.max(initial=int(model.frame_ids.max(initial=0)))) + 1
    keys = model.track_point.astype(np.int64) * f + model.track_frames
    order = np.argsort(keys, kind="stable")
    return f, keys[order], order


def observed_xy(model: SparseModel, point_ids: np.ndarray, frame_id: int,
                index: tuple[int, np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(N,2) the keypoint of point ``point_ids[i]`` in clip frame ``frame_id``; NaN where it has none.

    ``index`` is :func:`track_index` of the model (computed here when not given).
    """
    f, sorted_keys, order = index if index is not None else track_index(model)
    want = np.asarray(point_ids, np.int64) * f + int(frame_id)
    pos = np.clip(np.searchsorted(sorted_keys, want), 0, max(len(sorted_keys) - 1, 0))
    out = np.full((len(want), 2), np.nan)
    if len(sorted_keys):
        hit = sorted_keys[pos] == want
        out[hit] = model.track_xy[order[pos[hit]]]
    return out


def occlusion_radius(radius_at_384: float, width: int, height: int) -> float:
    """The z-buffer radius for a clip: ``radius_at_384`` scaled with its larger side, so it covers the
    same angle of view at every size. A fixed 4 px at 160 px spans 2.4x the surface it does at 384 px,
    where a tube wall's own depth changes by more than the 5% margin: with one occluder enough
    (``occlusion_min_count = 1``) that hid 57% of the long-gap labels of a 160 px clip (tests)."""
    return float(radius_at_384) * max(width, height) / 384.0


def frame_view(model: SparseModel, index: int, mask: np.ndarray, cfg: LabelConfig) -> FrameView:
    """Project every point into registered frame ``index`` and apply visibility and occlusion."""
    fid = int(model.frame_ids[index])
    pc = transform(model.cam_from_world[index], model.points3D)
    xy, z = project_with_distortion(pc, model.K, model.camera_model, model.dist)
    xy_pin, _ = project(pc, model.K)
    finite = np.isfinite(xy).all(axis=1) & (z > 1e-9)
    inside = np.zeros(len(z), bool)
    inside[finite] = inside_mask(mask, xy[finite])
    tp = model.track_point
    n = len(model.points3D)
    occ_cfg = cfg.occlusion
    visible = observed_near(tp, model.track_frames, n, fid, cfg.visibility_window)
    buf = observed_near(tp, model.track_frames, n, fid, occ_cfg.window) & finite & inside
    cand = np.flatnonzero(finite & inside)
    occ = occluded(xy[cand], z[cand], xy[buf], z[buf], occlusion_radius(occ_cfg.radius_px, model.width,
                                                                          model.height), occ_cfg.margin,
                   occ_cfg.min_count)
    usable = np.zeros(n, bool)
    usable[cand[~occ]] = True
    return FrameView(xy, xy_pin, z, usable, visible)


@dataclass
class SourceNeighbours:
    """The nearest neighbours, in one source frame, of the points any of its pairs can label.

    ``ids`` (sorted point ids: visible and usable in the frame, a superset of every pair's labels
    with this source) and ``nn`` (len(ids), m) int32, row i the indices into ``ids`` of point i's
    ``m`` nearest (itself first) by its projection ``xy`` in the frame.
    """

    ids: np.ndarray
    nn: np.ndarray


def source_neighbours(view: FrameView, m: int) -> SourceNeighbours:
    """One KD-tree query for all pairs of a source frame (:func:`pair_neighbours` filters it)."""
    ids = np.flatnonzero(view.visible & view.usable)
    m = min(m, len(ids))
    if m == 0:
        return SourceNeighbours(ids, np.zeros((len(ids), 0), np.int32))
    _, nn = cKDTree(np.asarray(view.xy[ids], np.float64)).query(view.xy[ids], k=m)
    return SourceNeighbours(ids, np.asarray(nn, np.int32).reshape(len(ids), m))


def pair_neighbours(src: SourceNeighbours, ids: np.ndarray, xs: np.ndarray, k: int) -> np.ndarray:
    """(N, k) indices into ``ids`` (a sorted subset of ``src.ids``; ``xs`` their source pixels) of
    each label's ``k`` nearest labels of the pair, itself left out: what a KD-tree of the pair's own
    labels gives (:func:`affine_outliers` without ``nn``).

    A point's nearest labels of the pair are the pair's members among its nearest points of the
    frame, in the same order, as long as ``k + 1`` of them are there; the rows where they are not
    (sparse pairs, long gaps) are queried in a KD-tree of the pair's labels. Exact except for the
    order of points at exactly equal distances.
    """
    n = len(ids)
    pos = np.searchsorted(src.ids, ids)
    member = np.full(len(src.ids), -1, np.int32)
    member[pos] = np.arange(n, dtype=np.int32)
    cand = member[src.nn[pos]]
    keep = cand >= 0
    cnt = np.cumsum(keep, axis=1, dtype=np.int32)
    full = cnt[:, -1] >= k + 1
    rest = np.flatnonzero(~full)
    keep &= cnt <= k + 1
    keep[rest] = False
    out = np.empty((n, k + 1), np.int64)
    out[full] = cand[keep].reshape(-1, k + 1)
    if len(rest):
        xs = np.asarray(xs, np.float64)
        _, nn = cKDTree(xs).query(xs[rest], k=k + 1)
        out[rest] = nn
    return out[:, 1:]


def affine_outliers(xs: np.ndarray, xt: np.ndarray, k: int, px: float,
                    nn: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool: ``xt`` is more than ``px`` from the leave-one-out local affine prediction.

    For every label the affine map ``x_s -> x_t`` is fitted by least squares to its ``k`` nearest
    labels in the source (itself excluded) and evaluated at its own ``x_s``. With fewer than
    ``k + 1`` labels nothing is flagged (too few to judge). ``nn``: those neighbours, (N, k)
    indices into ``xs`` (:func:`pair_neighbours`), else a KD-tree of ``xs`` finds them.
    """
    n = len(xs)
    out = np.zeros(n, bool)
    if k < 3 or n < k + 1:
        return out
    xs = np.asarray(xs, np.float64)
    xt = np.asarray(xt, np.float64)
    if nn is None:
        _, nn = cKDTree(xs).query(xs, k=k + 1)
        nn = nn[:, 1:]  # drop the point itself (distance 0; duplicates only make the test stricter)
    # Neighbour coordinates centred on the point, so the prediction is the fitted constant term:
    # the normal equations [[Sxx, Sxy, Sx], [Sxy, Syy, Sy], [Sx, Sy, k]] (+ a ridge, so collinear
    # neighbours stay solvable) solved for that term alone by its cofactors, all labels at once
    # (a batched 3x3 solve per label was most of the labelling time).
    dx, dy = xs[:, 0][nn] - xs[:, :1], xs[:, 1][nn] - xs[:, 1:]
    ux, uy = xt[:, 0][nn], xt[:, 1][nn]
    ridge = 1e-6
    sxx, sxy, sx = (dx * dx).sum(1) + ridge, (dx * dy).sum(1), dx.sum(1)
    syy, sy, s1 = (dy * dy).sum(1) + ridge, dy.sum(1), k + ridge
    c0, c1, c2 = sxy * sy - sx * syy, sxy * sx - sxx * sy, sxx * syy - sxy * sxy
    det = sxx * (syy * s1 - sy * sy) - sxy * (sxy * s1 - sx * sy) + sx * c0
    pred = np.stack([c0 * (dx * u).sum(1) + c1 * (dy * u).sum(1) + c2 * u.sum(1) for u in (ux, uy)], axis=1)
    pred /= det[:, None]
    return np.linalg.norm(xt - pred, axis=1) > px


def _pair_labels(va: FrameView, vb: FrameView, cfg: LabelConfig, seed: int,
                 src: SourceNeighbours | None = None) -> tuple[np.ndarray, int, int, int]:
    """Point ids labelled in one pair (checks 2-5 of the module docstring), with the candidates,
    RANSAC inliers and affine drops counted; ``src``: the source frame's neighbours
    (:func:`source_neighbours` of ``va``), else the affine check queries a KD-tree of the pair."""
    vis = va.visible & vb.visible if cfg.require_target_visibility else va.visible
    ids = np.flatnonzero(vis & va.usable & vb.usable)
    n_cand = len(ids)
    ids = ids[ransac_inliers(va.xy_pin[ids], vb.xy_pin[ids], "fundamental", cfg.ransac_px, cfg.ransac_confidence,
                             seed=seed)]
    n_inl = len(ids)
    n_aff = 0
    if cfg.affine_check_k:
        k, xs = cfg.affine_check_k, va.xy[ids]
        nn = pair_neighbours(src, ids, xs, k) if src is not None and len(ids) >= k + 1 else None
        bad = affine_outliers(xs, vb.xy[ids], k, cfg.affine_check_px, nn)
        n_aff = int(bad.sum())
        ids = ids[~bad]
    return ids, n_cand, n_inl, n_aff


def label_model(model: SparseModel, mask: np.ndarray, cfg: LabelConfig, seed: int,
                rng: np.random.Generator | None = None) -> LabelResult:
    """Labels for every registered pair up to ``cfg.max_gap`` apart (see the module docstring).

    Pairs are labelled in ``cfg.threads`` threads, one source frame at a time (its points' nearest
    neighbours found once for all of its pairs' affine checks: :func:`source_neighbours`, the same
    neighbours as a KD-tree per pair, at half its cost): each pair's checks depend on that pair
    alone (its RANSAC seeded with ``seed + pair index``; OpenCV's RNG is per thread) and the
    results are gathered in pair order, so the labels are the same bytes as in one thread.
    """
    from concurrent.futures import ThreadPoolExecutor

    cand_pairs = label_pairs(model.frame_ids, cfg.max_gap)
    pairs, pids = [], []
    n_cand = n_inl = n_aff = dropped = 0
    # label_pairs is source-major: each source frame's pairs are one run of consecutive indices
    starts = np.flatnonzero(np.r_[True, cand_pairs[1:, 0] != cand_pairs[:-1, 0]]) if len(cand_pairs) else []
    runs = [range(s, e) for s, e in zip(starts, [*starts[1:], len(cand_pairs)], strict=True)]
    # 2k + 4 neighbours per frame point: < 1% of a pair's labels then need a KD-tree of the pair
    m = 2 * cfg.affine_check_k + 4
    pq = point_quality(model)
    index = track_index(model)

    def source_run(run: range) -> list[tuple[np.ndarray, int, int, int]]:
        va = views[cand_pairs[run[0], 0]]
        src = source_neighbours(va, m) if cfg.affine_check_k else None
        return [_pair_labels(va, views[cand_pairs[p, 1]], cfg, seed + p, src) for p in run]

    def pair_out(pair: tuple[int, int], ids: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        a, b = pair
        va, vb = views[a], views[b]
        kp_s = observed_xy(model, ids, int(model.frame_ids[a]), index)
        kp_t = observed_xy(model, ids, int(model.frame_ids[b]), index)
        obs = ((~np.isnan(kp_s[:, 0])).astype(np.uint8) * OBSERVED_SOURCE
               | (~np.isnan(kp_t[:, 0])).astype(np.uint8) * OBSERVED_TARGET)
        return (np.concatenate([va.xy[ids], vb.xy[ids]], axis=1).astype(np.float32),
                {**{k: v[ids] for k, v in pq.items()}, "observed": obs,
                 "residual_s_px": np.linalg.norm(va.xy[ids] - kp_s, axis=1).astype(np.float32),
                 "residual_t_px": np.linalg.norm(vb.xy[ids] - kp_t, axis=1).astype(np.float32)})

    with ThreadPoolExecutor(max(1, cfg.threads)) as ex:
        views = list(ex.map(lambda i: frame_view(model, i, mask, cfg), range(len(model.frame_ids))))
        found = (r for rs in ex.map(source_run, runs) for r in rs)
        for (a, b), (ids, nc, ni, na) in zip(cand_pairs, found, strict=True):
            n_cand, n_inl, n_aff = n_cand + nc, n_inl + ni, n_aff + na
            if len(ids) < cfg.min_corr_per_pair:
                dropped += 1
                continue
            if cfg.max_corr_per_pair and len(ids) > cfg.max_corr_per_pair and rng is not None:
                ids = np.sort(rng.choice(ids, cfg.max_corr_per_pair, replace=False))
            pairs.append((int(a), int(b)))
            pids.append(ids)
        # each pair's stored coordinates and quality depend on that pair alone: threads, pair order
        outs = list(ex.map(pair_out, pairs, pids))
    corrs = [c for c, _ in outs]
    quality = [q for _, q in outs]
    counts = [len(c) for c in corrs]
    stats = {
        "pairs_considered": int(len(cand_pairs)),
        "pairs_labelled": int(len(pairs)),
        "pairs_dropped": int(dropped),
        "candidates": int(n_cand),
        "ransac_keep_ratio": float(n_inl / n_cand) if n_cand else 0.0,
        "affine_drop_ratio": float(n_aff / n_inl) if n_inl else 0.0,
        "corr_per_pair_mean": float(np.mean(counts)) if counts else 0.0,
        "corr_per_pair_min": int(min(counts)) if counts else 0,
    }
    return LabelResult(np.array(pairs, np.int32).reshape(-1, 2), corrs, stats, pids, quality)
