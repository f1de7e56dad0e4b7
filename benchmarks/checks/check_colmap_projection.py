"""COLMAP projection (colmap.project, through pycolmap) against the hand-written distortion it replaced.

Issue 12 item 21. Loads endomix/labels/sfm/labels.py as of commit c14a42e (the last with its own
SIMPLE_RADIAL / RADIAL / OPENCV formulas) from git and compares: projections of random points (some
behind the camera), unproject(project) round trips of models the old code lacked (fisheye ones
included), and label_model on the bladder clip (11 frames at 192 px, SIFT) with four distortion
settings. Run from the repo root (needs git and ../shared/data):

    PYTHONPATH=$PWD python benchmarks/checks/check_colmap_projection.py

Results in docs/sfm.md ("Stored coordinates").
"""

from __future__ import annotations

import dataclasses
import glob
import importlib.util
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

OLD_COMMIT = "c14a42e"


def _old_labels():
    src = subprocess.run(["git", "show", f"{OLD_COMMIT}:endomix/labels/sfm/labels.py"], capture_output=True,
                         text=True, check=True).stdout
    path = Path(tempfile.mkdtemp()) / "labels_old.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("labels_old", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["labels_old"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def _projections(old) -> None:
    from endomix.labels.sfm import colmap

    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-1.5, 1.5, (20000, 2)), rng.uniform(0.5, 4, 20000)]
    pts[:50, 2] *= -1  # behind the camera: projected too, callers drop them
    K = np.array([[200.0, 0, 95.5], [0, 210.0, 90.25], [0, 0, 1]])
    for model, dist in (("PINHOLE", []), ("SIMPLE_RADIAL", [-0.2]), ("RADIAL", [-0.15, 0.03]),
                        ("OPENCV", [-0.1, 0.02, 0.001, -0.002])):
        a, za = old.project_with_distortion(pts, K, model, np.array(dist))
        b, zb = colmap.project(pts, model, K, np.array(dist))
        same32 = np.array_equal(a.astype(np.float32), b.astype(np.float32))
        print(f"{model:14s} max |old - new| {np.abs(a - b).max():.3e} px, float32 identical {same32}, "
              f"z identical {np.array_equal(za, zb)}")
    front = pts[pts[:, 2] > 0]
    for model, dist in (("OPENCV_FISHEYE", [0.05, -0.01, 0.002, 0.0]), ("RADIAL_FISHEYE", [0.05, -0.01]),
                        ("FULL_OPENCV", [-0.1, 0.02, 0.001, -0.002, 0.001, 0.0, 0.0, 0.0]), ("FOV", [0.3])):
        xy, _ = colmap.project(front, model, K, np.array(dist))
        err = np.abs(colmap.unproject(xy, model, K, np.array(dist)) - front[:, :2] / front[:, 2:]).max()
        print(f"{model:14s} unproject(project) max error {err:.3e} (normalised)")


def _labels(old) -> None:
    from types import SimpleNamespace

    import endomix.labels.sfm.labels as new
    from endomix.config import override
    from endomix.labels.sfm.build import reconstruct_clip
    from endomix.labels.sfm.config import SfmConfig, flat_dict

    sys.path.insert(0, "tests")
    from test_build_sfm import make_clip

    files = sorted(glob.glob("../shared/data/bladder-cystoscopy/*.png"))
    frames = [cv2.resize(cv2.cvtColor(cv2.imread(p), cv2.COLOR_BGR2RGB), (192, 192), interpolation=cv2.INTER_AREA)
              for p in files]
    mask = np.stack(frames).max(axis=0).max(axis=-1) > 20
    cfg = override(SfmConfig(seed=0), {"matching.matcher": "sift", "labels.max_gap": 10})
    flat = SimpleNamespace(**flat_dict(cfg))  # the old module reads the config of its day, flat
    with tempfile.TemporaryDirectory() as td:
        model = reconstruct_clip(make_clip(Path(td) / "bladder_c0000", frames, mask, "bladder_c0000"),
                                 cfg, seed=0).model
    for name, dist in ((model.camera_model, model.dist), ("SIMPLE_RADIAL", [-0.2]),
                       ("OPENCV", [-0.1, 0.02, 0.001, -0.002]), ("RADIAL", [-0.15, 0.03])):
        m = dataclasses.replace(model, camera_model=name, dist=np.asarray(dist, np.float64))
        lo, ln = old.label_model(m, mask, flat, seed=0), new.label_model(m, mask, cfg.labels, seed=0)
        same = (np.array_equal(lo.pairs, ln.pairs) and len(lo.correspondences) == len(ln.correspondences)
                and all(np.array_equal(x, y) for x, y in zip(lo.correspondences, ln.correspondences, strict=True)))
        print(f"labels {name:14s} dist {np.round(np.asarray(dist, float), 4).tolist()}: "
              f"{len(lo.pairs)} pairs, byte-identical {same}")


if __name__ == "__main__":
    old = _old_labels()
    _projections(old)
    _labels(old)
