"""One pair's matches (:class:`MatchResult`) and their outputs: ``.npz``/``.json`` files and drawings."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from endomix.errors import InputError
from endomix.paths import atomic_write, temp_path


@dataclass
class MatchResult:
    """Matches of one pair, in pixels of the original images (integer pixel centres).

    ``xy0[k]`` in image 0 matches ``xy1[k]`` in image 1; ``scores`` are the cosine similarities at
    the heatmap argmax (baselines: their own confidence); ``inliers`` is the RANSAC mask (all true
    when RANSAC did not run). ``size0``/``size1`` are (width, height). ``stats`` holds counts and
    timings (``n_keypoints``, ``n_cycle``, ``forward_s``, ``match_s``, ``max_block_elems``, ...).
    The first three fields are build-sfm's ``MatchResult``.
    """

    xy0: np.ndarray
    xy1: np.ndarray
    scores: np.ndarray
    inliers: np.ndarray | None = None
    size0: tuple[int, int] = (0, 0)
    size1: tuple[int, int] = (0, 0)
    method: str = "endomatcher"
    config: dict[str, Any] = field(default_factory=dict)
    stats: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.xy0)

    @property
    def inlier_mask(self) -> np.ndarray:
        """The inlier mask, all true where no RANSAC ran."""
        return np.ones(len(self.xy0), bool) if self.inliers is None else np.asarray(self.inliers, bool)

    @property
    def n_inlier(self) -> int:
        """Number of RANSAC inliers (all matches when RANSAC did not run)."""
        return int(self.inlier_mask.sum())


def _result_arrays(r: MatchResult, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    meta = {"method": r.method, "config": r.config, "stats": r.stats, **(extra or {})}
    return {
        "xy0": np.asarray(r.xy0, np.float32).reshape(-1, 2),
        "xy1": np.asarray(r.xy1, np.float32).reshape(-1, 2),
        "scores": np.asarray(r.scores, np.float32).reshape(-1),
        "inliers": r.inlier_mask,
        "ransac": np.array(r.inliers is not None),
        "size0": np.array(r.size0, np.int64),
        "size1": np.array(r.size1, np.int64),
        "method": np.array(r.method),
        "config": np.array(json.dumps(meta, sort_keys=True, default=str)),
    }


def save_matches(path: str | Path, r: MatchResult, extra: dict[str, Any] | None = None) -> Path:
    """Write matches to ``.npz`` or ``.h5`` (keys in docs/matching.md), atomically."""
    out = Path(path)
    suffix = out.suffix.lower()
    if suffix not in (".npz", ".h5", ".hdf5"):
        raise InputError(f"--out {out}: use a .npz or .h5 file name")
    out.parent.mkdir(parents=True, exist_ok=True)
    arrays = _result_arrays(r, extra)
    tmp = temp_path(out, str(os.getpid()))
    try:
        if suffix == ".npz":
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)
        else:
            import h5py

            with h5py.File(tmp, "w") as f:
                for k, v in arrays.items():
                    if v.dtype.kind == "U":
                        f.attrs[k] = str(v)
                    else:
                        f.create_dataset(k, data=v)
                f.attrs["schema"] = "endomix.matches"
                f.attrs["schema_version"] = 1
        tmp.replace(out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return out


def load_matches(path: str | Path) -> MatchResult:
    """Read a file written by :func:`save_matches`."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"matches file {p} not found")
    if p.suffix.lower() == ".npz":
        with np.load(p, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        meta = json.loads(str(d["config"]))
    else:
        import h5py

        with h5py.File(p, "r") as f:
            d = {k: f[k][()] for k in f}
            meta = json.loads(str(f.attrs["config"]))
            d["method"] = f.attrs["method"]
    return MatchResult(d["xy0"], d["xy1"], d["scores"], d["inliers"] if bool(d["ransac"]) else None,
                       tuple(int(v) for v in d["size0"]), tuple(int(v) for v in d["size1"]),
                       str(d["method"]), meta.get("config", {}), meta.get("stats", {}))


def draw_matches(img0: np.ndarray, img1: np.ndarray, r: MatchResult, max_lines: int = 300,
                 title: str | None = None, errors: np.ndarray | None = None, threshold: float = 3.0
                 ) -> np.ndarray:
    """The pair side by side under a title and a legend with counts (:func:`matcher.draw.match_figure`).

    Lines are coloured by ground-truth correctness when ``errors`` are given, else by RANSAC when it
    ran (``r.inliers``), else marked "not verified"; at most ``max_lines`` are drawn (said so).
    """
    from matcher.draw import match_figure

    return match_figure(img0, img1, r.xy0, r.xy1, title or r.method, inliers=r.inliers, errors=errors,
                        threshold=threshold, max_lines=max_lines)


def save_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an RGB image as PNG, atomically."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise InputError(f"could not encode {out}")
    return atomic_write(out, buf.tobytes(), temp_path(out, str(os.getpid())))
