"""Check a dataset: manifest, checksums, schema, dtypes and coordinate sanity."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from endomix.errors import EndomixError
from endomix.shards.builder import sha256_file
from endomix.shards.format import CLIPS_GROUP, LABEL_TYPES, OBSERVED_SOURCE, OBSERVED_TARGET, QUALITY_FIELDS
from endomix.shards.reader import decode_frame, load_manifest, open_shard

_REQUIRED = {"frames", "fov_masks", "pairs", "corr_offsets", "corr", "frame_ids"}


def verify_dataset(dataset: str | Path, deep: bool = True, decode: bool = False) -> list[str]:
    """Return a list of problems (empty when the dataset is sound).

    Checks each shard's SHA-256 and size against the manifest (this alone catches any flipped
    byte), the schema attributes, the dtypes (float32 coordinates, int32 pairs, int64 offsets),
    offset monotonicity and, with ``deep``, that every correspondence is finite and inside its
    frames. ``decode`` also decodes every frame and checks every label array (masks, K, poses,
    homographies, frame ids): slow, and what to run on data whose manifest you do not trust.
    A dataset that holds no pairs is a problem: an empty build never verifies.
    """
    problems: list[str] = []
    try:
        man = load_manifest(dataset)
    except EndomixError as exc:
        return [str(exc)]
    root = Path(dataset)
    totals = {"clips": 0, "pairs": 0, "correspondences": 0}
    for s in man.get("shards", []):
        path = root / s["file"]
        if not path.is_file():
            problems.append(f"{s['file']}: missing")
            continue
        if path.stat().st_size != s["bytes"] or sha256_file(path) != s["sha256"]:
            problems.append(f"{s['file']}: checksum differs from the manifest (file changed or corrupt)")
            continue
        try:
            f = open_shard(path)
        except EndomixError as exc:
            problems.append(str(exc))
            continue
        with f:
            counts = json.loads(f.attrs["counts"])
            for k in totals:
                totals[k] += counts[k]
            for name in f[CLIPS_GROUP]:
                problems += _check_clip(f[CLIPS_GROUP][name], f"{s['file']}:{name}", deep)
                if decode and not problems:
                    problems += _decode_clip(f[CLIPS_GROUP][name], f"{s['file']}:{name}")
    for k, v in totals.items():
        if man.get("totals", {}).get(k) != v:
            problems.append(f"manifest total {k}={man.get('totals', {}).get(k)} but shards hold {v}")
    if not problems and totals["pairs"] == 0:
        problems.append(f"holds no pairs: the build produced nothing ({len(man.get('failures', []))} input(s) "
                        "failed; see the manifest's failures) and must not be used")
    return problems


def _decode_clip(g, where: str) -> list[str]:
    """Decode every frame and check every label array of one clip group."""
    out = []
    n, h, w = len(g["frames"]), int(g.attrs["height"]), int(g.attrs["width"])
    encoding = str(g.attrs.get("frame_encoding", "png"))
    for i in range(n):
        try:
            img = np.asarray(g["frames"][i]) if encoding == "raw" else decode_frame(g["frames"][i])
        except EndomixError:
            out.append(f"{where}: frame {i} does not decode")
            continue
        if img.shape != (h, w, 3) or img.dtype != np.uint8:
            out.append(f"{where}: frame {i} decodes to {img.shape} {img.dtype}, expected ({h}, {w}, 3) uint8")
    masks = g["fov_masks"][()]
    if masks.shape != (n, h, w) or not np.isin(masks, (0, 1)).all():
        out.append(f"{where}: fov_masks must be (N,H,W) of 0/1, got {masks.shape}")
    if len(g["frame_ids"]) != n:
        out.append(f"{where}: {len(g['frame_ids'])} frame_ids for {n} frames")
    shapes = {"K": (n, 3, 3), "cam_from_world": (n, 4, 4), "homographies": (len(g["pairs"]), 3, 3)}
    if "distortion" in g:
        shapes["distortion"] = (n, g["distortion"].shape[-1])
    for name, shape in shapes.items():
        if name not in g:
            continue
        a = g[name][()]
        if a.shape != shape:
            out.append(f"{where}: {name} must be {shape}, got {a.shape}")
        elif not np.all(np.isfinite(a)):
            out.append(f"{where}: {name} holds non-finite values")
        elif name == "cam_from_world" and (not np.allclose(a[:, 3], [0, 0, 0, 1]) or not np.allclose(
                a[:, :3, :3] @ a[:, :3, :3].transpose(0, 2, 1), np.eye(3), atol=1e-4)):
            out.append(f"{where}: cam_from_world is not a rigid transform")
    return out


def _check_clip(g, where: str, deep: bool) -> list[str]:
    out = []
    missing = _REQUIRED - set(g.keys())
    if missing:
        return [f"{where}: missing datasets {sorted(missing)}"]
    if g.attrs.get("label_type") not in LABEL_TYPES:
        out.append(f"{where}: unknown label type {g.attrs.get('label_type')!r}")
    if g["corr"].dtype != np.float32:
        out.append(f"{where}: corr dtype {g['corr'].dtype}, expected float32")
    if g["pairs"].dtype != np.int32:
        out.append(f"{where}: pairs dtype {g['pairs'].dtype}, expected int32")
    if g["corr_offsets"].dtype != np.int64:
        out.append(f"{where}: corr_offsets dtype {g['corr_offsets'].dtype}, expected int64")
    n = len(g["frames"])
    pairs = g["pairs"][()]
    offs = g["corr_offsets"][()]
    if len(offs) != len(pairs) + 1 or offs[0] != 0 or np.any(np.diff(offs) < 0) or offs[-1] != len(g["corr"]):
        out.append(f"{where}: corr_offsets inconsistent with pairs/corr")
        return out
    if len(pairs) and (pairs.min() < 0 or pairs.max() >= n):
        out.append(f"{where}: pair frame index out of range")
    if "corr_quality" in g:
        out += _check_quality(g["corr_quality"], len(g["corr"]), where, deep)
    if deep:
        out += _non_finite_labels(g, where, pairs, offs)
    if deep and len(g["corr"]):
        c = g["corr"][()]
        h, w = int(g.attrs["height"]), int(g.attrs["width"])
        lo, hi_x, hi_y = -0.5, w - 0.5, h - 0.5
        with np.errstate(invalid="ignore"):
            bad = (c[:, [0, 2]] < lo) | (c[:, [0, 2]] > hi_x) | (c[:, [1, 3]] < lo) | (c[:, [1, 3]] > hi_y)
        if bad.any():
            out.append(f"{where}: {int(bad.any(axis=1).sum())} correspondences outside the image")
    return out


#: Label arrays checked for NaN and inf: one row per pair or per frame.
_PER_PAIR = ("homographies",)
_PER_FRAME = ("K", "cam_from_world", "distortion")


def _non_finite_labels(g, where: str, pairs: np.ndarray, offs: np.ndarray) -> list[str]:
    """Every non-finite value of the correspondences, homographies, K, poses and distortion, as problems
    naming the pairs they label (a value read from the file: a matching checksum does not vouch for it)."""
    out = []

    def named(bad_pairs: np.ndarray) -> str:
        i = int(bad_pairs[0])
        return (f"{len(bad_pairs)} pair(s), first pair {i} (frames {int(pairs[i, 0])}-{int(pairs[i, 1])})")

    if len(g["corr"]):
        c = g["corr"][()]
        rows = np.flatnonzero(~np.isfinite(c).all(axis=1))
        if len(rows):
            pair_of = np.unique(np.searchsorted(offs, rows, side="right") - 1)
            out.append(f"{where}: non-finite correspondences ({len(rows)}) in {named(pair_of)}")
    for name in (*_PER_PAIR, *_PER_FRAME):
        if name not in g:
            continue
        a = np.asarray(g[name][()])
        if a.dtype.kind not in "fiu" or a.ndim == 0:
            out.append(f"{where}: {name} is not an array of numbers ({a.dtype}, shape {a.shape})")
            continue
        bad_rows = np.flatnonzero(~np.isfinite(a.reshape(len(a), -1)).all(axis=1))
        if not len(bad_rows):
            continue
        if name in _PER_PAIR:
            bad_pairs = bad_rows[bad_rows < len(pairs)]
        else:
            bad_pairs = np.flatnonzero(np.isin(pairs, bad_rows).any(axis=1)) if len(pairs) else bad_rows[:0]
        what = f"non-finite {name}"
        if name in _PER_FRAME:
            what += f" (frame {int(bad_rows[0])}" + (f" and {len(bad_rows) - 1} more)" if len(bad_rows) > 1 else ")")
        out.append(f"{where}: {what} in {named(bad_pairs)}" if len(bad_pairs) else f"{where}: {what}")
    return out


def _check_quality(q, n_corr: int, where: str, deep: bool) -> list[str]:
    """The per-correspondence quality group: every field, one row per correspondence, in range."""
    out = []
    missing = set(QUALITY_FIELDS) - set(q.keys())
    if missing:
        return [f"{where}: corr_quality lacks {sorted(missing)}"]
    for name, dtype in QUALITY_FIELDS.items():
        if q[name].dtype != dtype:
            out.append(f"{where}: corr_quality/{name} dtype {q[name].dtype}, expected {np.dtype(dtype)}")
        if len(q[name]) != n_corr:
            out.append(f"{where}: corr_quality/{name} has {len(q[name])} rows for {n_corr} correspondences")
    if out or not deep or n_corr == 0:
        return out
    tl, ang, err, obs = (q[k][()] for k in ("track_length", "tri_angle_deg", "point_error_px", "observed"))
    if tl.min() < 2:
        out.append(f"{where}: corr_quality/track_length below 2 (a 3D point needs two observations)")
    if not (np.all(np.isfinite(ang)) and ang.min() >= 0 and ang.max() <= 180):
        out.append(f"{where}: corr_quality/tri_angle_deg outside [0, 180]")
    if not (np.all(np.isfinite(err)) and err.min() >= 0):
        out.append(f"{where}: corr_quality/point_error_px negative or not finite")
    if obs.max() > OBSERVED_SOURCE | OBSERVED_TARGET:
        out.append(f"{where}: corr_quality/observed has bits other than source (1) and target (2)")
    for name, bit in (("residual_s_px", OBSERVED_SOURCE), ("residual_t_px", OBSERVED_TARGET)):
        r = q[name][()]
        seen = (obs & bit) > 0
        if np.any(np.isnan(r) != ~seen) or np.any(r[seen] < 0):
            out.append(f"{where}: corr_quality/{name} must be >= 0 where observed and NaN elsewhere")
    return out
