"""Cameras: the clip's camera (:class:`CameraSpec`, ``--camera``), COLMAP's parameter vector in our
convention, and projection through any COLMAP camera model (``pycolmap.Camera``).

COLMAP's distortion maths runs only here, through pycolmap: :func:`project`, :func:`unproject` and
:func:`distort_normalized` apply K in numpy (our convention) around a unit-focal COLMAP camera.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from endomix.errors import InputError
from endomix.labels.sfm.config import CAMERA_MODELS


@dataclass(frozen=True)
class CameraSpec:
    """The shared camera of a clip: a COLMAP model to estimate, or fixed intrinsics (``K`` given)."""

    model: str
    K: np.ndarray | None = None  # our convention; when set the intrinsics are held fixed
    dist: np.ndarray | None = None  # a fixed camera's distortion (the model's extra parameters)

    @property
    def fixed(self) -> bool:
        """Whether the intrinsics are known and held fixed."""
        return self.K is not None

    def to_dict(self) -> dict:
        """A fixed camera as JSON: model, K (our convention) and distortion (a video's shared camera)."""
        return {"model": self.model, "K": np.asarray(self.K).tolist(), "dist": np.asarray(self.dist).tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> CameraSpec:
        """The inverse of :meth:`to_dict`."""
        return cls(str(d["model"]), np.asarray(d["K"], np.float64).reshape(3, 3),
                   np.asarray(d["dist"], np.float64).reshape(-1))


DIST_PARAMS = {"PINHOLE": 0, "SIMPLE_RADIAL": 1, "OPENCV": 4}


def parse_camera(camera: str, width: int, height: int) -> CameraSpec:
    """``SIMPLE_RADIAL`` / ``PINHOLE`` / ``OPENCV``, or known intrinsics held fixed: a K.txt (3x3, at
    the clip's size, no distortion) or a camera.json ``{"model": M, "K": 3x3, "dist": [...]}`` with M
    one of those models and its distortion (SIMPLE_RADIAL: [k], fx = fy; OPENCV: [k1, k2, p1, p2]).
    K is in our convention (pixel centres at integers); the +0.5 is added here only."""
    if camera in CAMERA_MODELS:
        return CameraSpec(camera)
    p = Path(camera).expanduser()
    if not p.is_file():
        raise InputError(f"--camera {camera}: not a camera model ({', '.join(CAMERA_MODELS)}) and no such "
                         "file; pass a model name, a K.txt with a 3x3 intrinsics matrix or a camera.json")
    model, dist = "PINHOLE", np.zeros(0)
    try:
        if p.suffix == ".json":
            spec = json.loads(p.read_text())
            model = str(spec.get("model", "PINHOLE"))
            K = np.asarray(spec["K"], np.float64).reshape(3, 3)
            dist = np.asarray(spec.get("dist", []), np.float64).reshape(-1)
        else:
            K = np.load(p) if p.suffix == ".npy" else np.loadtxt(p)
            K = np.asarray(K, np.float64).reshape(3, 3)
    except (ValueError, OSError, KeyError, TypeError):
        raise InputError(f"--camera {p}: could not read a 3x3 matrix (9 numbers, row-major; in a .json: "
                         '{"model": ..., "K": [[...], [...], [...]], "dist": [...]})') from None
    if model not in DIST_PARAMS or len(dist) != DIST_PARAMS[model]:
        raise InputError(f"--camera {p}: model {model!r} with {len(dist)} distortion values; use PINHOLE (0), "
                         "SIMPLE_RADIAL (1: k) or OPENCV (4: k1 k2 p1 p2)")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or not np.all(np.isfinite(dist)):
        raise InputError(f"--camera {p}: not an intrinsics matrix (need fx, fy > 0 and last row 0 0 1)")
    if model == "SIMPLE_RADIAL" and not np.isclose(K[0, 0], K[1, 1]):
        raise InputError(f"--camera {p}: SIMPLE_RADIAL has one focal length but fx != fy; use OPENCV")
    if not (-0.5 <= K[0, 2] <= width - 0.5 and -0.5 <= K[1, 2] <= height - 0.5):
        raise InputError(f"--camera {p}: principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) is outside the "
                         f"{width}x{height} clip; K must be given at the clip's size")
    return CameraSpec(model, K, dist)


def colmap_params(model: str, K: np.ndarray, dist: np.ndarray) -> list[float]:
    """COLMAP's parameter vector of a camera in our convention (principal point moved by +0.5)."""
    cx, cy = float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5
    d = [float(v) for v in np.asarray(dist, np.float64).reshape(-1)]
    if model in ("SIMPLE_RADIAL", "SIMPLE_PINHOLE"):
        return [float(K[0, 0]), cx, cy, *d]
    return [float(K[0, 0]), float(K[1, 1]), cx, cy, *d]


def scale_camera_params(model: str, params: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """COLMAP's parameter vector of a camera after resizing its images by ``(sx, sy)``: focal lengths
    scaled, the principal point (COLMAP's, at +0.5) scaled as ``c * s`` (which is
    ``(c' + 0.5) * s - 0.5`` in our convention, then +0.5), distortion of normalised coordinates kept."""
    import pycolmap

    cam = pycolmap.Camera.create_from_model_name(1, model, 1.0, 1, 1)
    out = np.asarray(params, np.float64).copy()
    fi, pi = list(cam.focal_length_idxs()), list(cam.principal_point_idxs())
    if len(fi) == 1:
        if not np.isclose(sx, sy, rtol=1e-2):
            raise InputError(f"camera model {model} has one focal length; resize keeping the aspect ratio")
        out[fi[0]] *= float(np.sqrt(sx * sy))  # the two differ by the rounding of the size only
    else:
        out[fi[0]] *= sx
        out[fi[1]] *= sy
    out[pi[0]] *= sx
    out[pi[1]] *= sy
    return out


def _normalised_camera(model: str, dist: np.ndarray):
    """A pycolmap.Camera of any COLMAP ``model`` with unit focal length, principal point 0 and the
    model's extra parameters ``dist`` (empty = no distortion): its img_from_cam is the model's
    distortion of normalised coordinates, cam_from_img its inverse.

    K is applied outside (in numpy, our convention) rather than through COLMAP's focal and principal
    point: a K whose fx != fy or with skew is applied as given, whatever focal layout the model has,
    and no pixel-centre shift enters (normalised coordinates have none).
    """
    import pycolmap

    dist = np.asarray(dist, np.float64).reshape(-1)
    try:
        # Width and height do not enter img_from_cam / cam_from_img.
        cam = pycolmap.Camera.create_from_model_name(1, model, 1.0, 1, 1)
    except Exception as e:  # pycolmap's own error type for an unknown model name
        raise ValueError(f"camera model {model} is not a COLMAP camera model") from e
    params = np.asarray(cam.params, np.float64).copy()
    ei = list(cam.extra_params_idxs())
    if len(dist) not in (0, len(ei)):
        raise ValueError(f"camera model {model} has {len(ei)} distortion parameters, got {len(dist)}")
    params[list(cam.focal_length_idxs())] = 1.0
    params[list(cam.principal_point_idxs())] = 0.0
    params[ei] = dist if len(dist) else 0.0
    cam.params = params
    return cam


def distort_normalized(u: np.ndarray, v: np.ndarray, model: str,
                       dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply a COLMAP camera model's distortion to normalised image coordinates ``(u, v)``
    (``pycolmap.Camera.img_from_cam``; any COLMAP model, fisheye ones included)."""
    u, v = np.asarray(u, np.float64), np.asarray(v, np.float64)
    if u.size == 0:
        return u.copy(), v.copy()
    p = np.stack([u.reshape(-1), v.reshape(-1), np.ones(u.size)], axis=1)
    with np.errstate(invalid="ignore"):
        d = np.asarray(_normalised_camera(model, dist).img_from_cam(p, check_cheirality=False), np.float64)
    return d[:, 0].reshape(u.shape), d[:, 1].reshape(v.shape)


def project(points_cam: np.ndarray, model: str, K: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (N,3) to pixels (N,2) through a COLMAP camera ``model``, and z-depths (N,).

    ``K`` and the returned pixels are in our convention (integer pixel centres). Points behind the
    camera are projected too, through ``(x/z, y/z)``: callers keep ``z > 0``.
    """
    p = np.asarray(points_cam, np.float64).reshape(-1, 3)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = p[:, 0] / z, p[:, 1] / z
    ud, vd = distort_normalized(u, v, model, dist)
    x = K[0, 0] * ud + K[0, 1] * vd + K[0, 2]
    y = K[1, 1] * vd + K[1, 2]
    return np.stack([x, y], axis=1), z


def unproject(xy: np.ndarray, model: str, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Pixels (N,2) in our convention to undistorted normalised camera coordinates (N,2), the rays
    ``(x, y, 1)`` (``pycolmap.Camera.cam_from_img``); the inverse of :func:`project`."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    if not len(xy):
        return np.zeros((0, 2))
    K = np.asarray(K, np.float64)
    vd = (xy[:, 1] - K[1, 2]) / K[1, 1]
    ud = (xy[:, 0] - K[0, 2] - K[0, 1] * vd) / K[0, 0]
    return np.asarray(_normalised_camera(model, dist).cam_from_img(np.stack([ud, vd], axis=1)), np.float64)


def _camera(spec: CameraSpec, width: int, height: int, focal_factor: float):
    import pycolmap

    if spec.fixed:
        K = spec.K
        cam = pycolmap.Camera.create_from_model_name(1, spec.model, float(K[0, 0]), width, height)
        cam.params = colmap_params(spec.model, K, spec.dist if spec.dist is not None else np.zeros(0))
        cam.has_prior_focal_length = True
        return cam
    f = focal_factor * max(width, height)
    return pycolmap.Camera.create_from_model_name(1, spec.model, f, width, height)
