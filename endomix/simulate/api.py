"""``simulate(out_dir, cfg)``: render a clip and write it with its exact ground truth.

The output is the ``generic`` ground-truth layout of docs/layouts.md. Everything is built from
``cfg`` alone; random draws use ``np.random.SeedSequence([seed, stream, ...])`` with fixed streams
(0 geometry, 1 texture, 2 trajectory, 3 sensor noise per frame), so the same config gives the same
frames, depth and poses, byte for byte, whatever the number of threads.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from endomix import __version__
from endomix.config import to_dict
from endomix.errors import InputError
from endomix.imagefiles import imwrite, video_path
from endomix.locking import output_lock
from endomix.progress import progress
from endomix.simulate.camera import camera_rays, fov_mask, fov_radius_px, intrinsics
from endomix.simulate.config import SimulateConfig
from endomix.simulate.render import Shading, coarse_start, raycast, shade, tone_map
from endomix.simulate.scene import Lumen, make_lumen
from endomix.simulate.texture import Atlas, make_atlas
from endomix.simulate.trajectory import HORIZON_S, Trajectory, make_trajectory

log = logging.getLogger(__name__)

SCHEMA = "endomix.simulate"
SCHEMA_VERSION = 1
STREAM_GEOMETRY, STREAM_TEXTURE, STREAM_TRAJECTORY, STREAM_NOISE = 0, 1, 2, 3
MAX_DEPTH_RADII = 12.0  # rays are followed this many lumen radii; beyond, the lumen is black anyway
MAX_ATLAS_TEXELS = 24_000_000


def _rng(seed: int, *stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, *stream]))


@dataclass(frozen=True)
class Simulation:
    """Everything needed to render any frame of a clip (built once by :func:`build`)."""

    cfg: SimulateConfig
    lumen: Lumen
    atlas: Atlas
    trajectory: Trajectory
    K: np.ndarray
    mask: np.ndarray
    pix: np.ndarray  # flat indices of the pixels inside the FOV
    rays: np.ndarray  # (M,3) camera-frame rays with z = 1
    radial: np.ndarray  # (M,) image radius / FOV radius
    t_max: float


def build(cfg: SimulateConfig) -> Simulation:
    """Draw the lumen, texture and trajectory for ``cfg`` (no rendering)."""
    cfg.validate()
    r = cfg.lumen_radius
    horizon = max(cfg.frames / cfg.fps, HORIZON_S)
    t_max = MAX_DEPTH_RADII * r
    # The wall must be defined behind the start and beyond the farthest visible point.
    s_range = (-4.0 * r - 10.0, 1.45 * cfg.speed_mm_s * horizon + 0.8 * t_max + 10.0)
    lumen = make_lumen(cfg.scene, r, _rng(cfg.seed, STREAM_GEOMETRY), s_range)
    # A texel about the size of a pixel's footprint at ~0.6 radii, limited in memory.
    texel = r / 200.0 * 384.0 / cfg.size
    area = (s_range[1] - s_range[0]) * 2.0 * np.pi * r
    texel = max(texel, float(np.sqrt(area / MAX_ATLAS_TEXELS)))
    atlas = make_atlas(lumen, s_range, texel, _rng(cfg.seed, STREAM_TEXTURE))
    traj = make_trajectory(
        lumen, cfg.frames, cfg.fps, cfg.speed_mm_s, cfg.max_rotation_deg, _rng(cfg.seed, STREAM_TRAJECTORY)
    )
    K = intrinsics(cfg.size, cfg.fov_deg, cfg.fov_circle)
    mask = fov_mask(cfg.size, cfg.fov_circle)
    pix, rays = camera_rays(K, mask)
    radial = np.hypot(rays[:, 0] * K[0, 0], rays[:, 1] * K[1, 1]) / fov_radius_px(cfg.size, cfg.fov_circle)
    return Simulation(cfg, lumen, atlas, traj, K, mask, pix, rays, radial, t_max)


def render_frame(sim: Simulation, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame ``i``: RGB uint8 (H,W,3) and z-depth float32 (H,W) in mm (0 where there is no wall)."""
    cfg = sim.cfg
    T = sim.trajectory.cam_from_world[i]
    R_cw = T[:3, :3]
    centre = -R_cw.T @ T[:3, 3]
    dirs = sim.rays @ R_cw  # world directions: R_wc @ d = d @ R_cw
    start = coarse_start(sim.lumen, centre, R_cw, sim.K, cfg.size, sim.t_max, sim.pix)
    t, surf = raycast(sim.lumen, centre, dirs, sim.t_max, start)
    sh = Shading(cfg.light, cfg.specular, cfg.vignetting, cfg.noise, exposure_radius=sim.lumen.radius)
    rad = shade(sim.lumen, sim.atlas, dirs, sim.rays, t, surf, float(sim.K[0, 0]), sim.radial, sh)
    hit = np.isfinite(t)
    n = cfg.size * cfg.size
    img = np.zeros((n, 3), np.float64)
    img[sim.pix[hit]] = tone_map(rad) * 255.0
    if cfg.noise > 0:
        noise = _rng(cfg.seed, STREAM_NOISE, i).standard_normal((len(sim.pix), 3)) * cfg.noise
        img[sim.pix] += noise
    rgb = np.clip(np.rint(img), 0, 255).astype(np.uint8).reshape(cfg.size, cfg.size, 3)
    depth = np.zeros(n, np.float32)
    depth[sim.pix[hit]] = t[hit].astype(np.float32)
    return rgb, depth.reshape(cfg.size, cfg.size)


def render_frames(sim: Simulation, indices, threads: int = 1):
    """Yield ``(i, rgb, depth)`` for ``indices`` in order, rendering ``threads`` frames at a time.

    Frames are independent, and NumPy releases the GIL in its array loops, so threads give real
    parallelism; the output does not depend on ``threads``.
    """
    indices = list(indices)
    if threads <= 1:
        for i in indices:
            yield (i, *render_frame(sim, i))
        return
    with ThreadPoolExecutor(max_workers=threads) as pool:
        for start in range(0, len(indices), 2 * threads):
            chunk = indices[start : start + 2 * threads]
            for i, (rgb, depth) in zip(chunk, pool.map(lambda j: render_frame(sim, j), chunk), strict=True):
                yield i, rgb, depth


def default_threads() -> int:
    """Threads for rendering: the CPUs this process may use, at most 4."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        n = os.cpu_count() or 1
    return max(1, min(4, n))


def _meta(sim: Simulation, video: dict | None) -> dict:
    cfg = sim.cfg
    L = sim.lumen
    return {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "generator": f"endomix {__version__}",
        "scene": cfg.scene,
        "seed": cfg.seed,
        "fps": cfg.fps,
        "n_frames": cfg.frames,
        "size": [cfg.size, cfg.size],
        "units": "mm",
        "depth": "z-depth along the optical axis, float32, mm; 0 = no surface (outside the FOV or beyond "
        f"{sim.t_max:.0f} mm)",
        "poses": "cam_from_world, X_cam = T @ X_world; camera looks along +z, x right, y down",
        "pixel_centres": "integer",
        "K": sim.K.tolist(),
        "fov": {
            "fov_deg": cfg.fov_deg,
            "radius_px": fov_radius_px(cfg.size, cfg.fov_circle),
            "centre_px": [(cfg.size - 1) / 2.0] * 2,
        },
        "lumen": {
            "kind": L.kind,
            "radius_mm": L.radius,
            "fold_period_mm": L.period,
            "fold_height_mm": L.fold_height,
            "lipschitz": L.lipschitz,
            "max_depth_mm": sim.t_max,
        },
        "texture": {"texel_mm": sim.atlas.texel, "atlas_shape": [sim.atlas.rows, sim.atlas.n_theta]},
        "trajectory": sim.trajectory.summary,
        "config": to_dict(cfg),
        "video": video,
        "complete": True,
    }


def simulate(
    out_dir: str | Path, cfg: SimulateConfig, overwrite: bool = False, threads: int | None = None
) -> dict:
    """Render ``cfg`` into ``out_dir`` in the generic ground-truth layout; returns a summary.

    The clip is written into a hidden temporary folder beside ``out_dir`` and renamed into place when
    complete (``meta.json`` is written last), so ``out_dir`` is never half-written. An existing
    ``out_dir`` is an error unless ``overwrite``.
    """
    out_dir = Path(out_dir)
    if out_dir.is_symlink():
        # Replace the folder the link points to (renaming the link itself would leave it behind as .old-*).
        out_dir = Path(os.path.realpath(out_dir))
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    # The lock sits beside out_dir (out_dir itself is swapped by a rename): a second simulate into the
    # same --out is refused instead of silently replacing the first one's clip.
    with output_lock(out_dir.parent, name=_hidden(out_dir.name, ".lock"), remove=True):
        return _simulate_locked(out_dir, cfg, overwrite, threads)


def _hidden(name: str, suffix: str) -> str:
    """``.NAME<suffix>``, or a hashed stand-in when that would pass the 255-byte limit of a file name."""
    full = f".{name}{suffix}"
    if len(os.fsencode(full)) <= 255:
        return full
    import hashlib

    return f".{hashlib.sha1(os.fsencode(name)).hexdigest()[:16]}{suffix}"


def _simulate_locked(out_dir: Path, cfg: SimulateConfig, overwrite: bool, threads: int | None) -> dict:
    if out_dir.exists() and not overwrite:
        raise InputError(f"output folder {out_dir} already exists; pass --overwrite or choose another --out")
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(
            f"output path {out_dir} exists and is not a folder; remove it or choose another --out"
        )
    if out_dir.exists():
        _check_replaceable(out_dir)
    if cfg.video:
        video_path(out_dir)  # refuse a path OpenCV's video writer cannot take before rendering anything
    t0 = time.perf_counter()
    sim = build(cfg)
    t_build = time.perf_counter() - t0
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.parent / _hidden(out_dir.name, f".tmp-{uuid.uuid4().hex[:8]}")
    (tmp / "frames").mkdir(parents=True)
    try:
        video_info = _write(sim, tmp, threads or default_threads())
        if out_dir.exists():
            old = out_dir.parent / _hidden(out_dir.name, f".old-{uuid.uuid4().hex[:8]}")
            out_dir.rename(old)
            tmp.rename(out_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    elapsed = time.perf_counter() - t0
    summary = {
        "out": str(out_dir),
        "scene": cfg.scene,
        "frames": cfg.frames,
        "size": cfg.size,
        "seed": cfg.seed,
        "seconds": elapsed,
        "build_seconds": t_build,
        "frames_per_s": cfg.frames / max(elapsed, 1e-9),
        "video": video_info,
        **{k: sim.trajectory.summary[k] for k in ("rotation_max_deg", "translation_path_mm", "step_mm_mean")},
    }
    log.info(
        "simulated %d frames (%s, %dx%d) into %s in %.1f s; rotation %.1f deg, travel %.1f mm",
        cfg.frames,
        cfg.scene,
        cfg.size,
        cfg.size,
        out_dir,
        elapsed,
        summary["rotation_max_deg"],
        summary["translation_path_mm"],
    )
    return summary


MARKER = ".endomix-simulate"  # written into every output: --overwrite replaces only folders holding it
_WRITTEN = {MARKER, "frames", "depth.npy", "video.mp4", "cam_from_world.npy", "K.txt", "fov_mask.png",
            "meta.json"}


def _check_replaceable(out_dir: Path) -> None:
    """Refuse to replace a folder that this command did not write, or that holds anything else."""
    names = {p.name for p in out_dir.iterdir()}
    if names and MARKER not in names:
        raise InputError(f"--overwrite refuses to delete {out_dir}: it was not written by endomix simulate (no "
                         f"{MARKER} marker); remove it yourself or choose another --out")
    other = sorted(names - _WRITTEN)
    frames = out_dir / "frames"
    if frames.is_dir():
        other += [f"frames/{p.name}" for p in sorted(frames.iterdir()) if not p.name.endswith(".png")]
    if other:
        raise InputError(f"--overwrite refuses to delete {out_dir}: it holds files endomix simulate did not "
                         f"write ({', '.join(other[:3])}); move them or choose another --out")


def _write(sim: Simulation, tmp: Path, threads: int) -> dict | None:
    cfg = sim.cfg
    (tmp / MARKER).write_text("written by endomix simulate; --overwrite may replace this folder\n")
    n, s = cfg.frames, cfg.size
    # Written frame by frame with plain writes, not a memory map: a full disk under a memory map is a
    # SIGBUS, under a write an OSError the CLI reports in one line.
    depth = open(tmp / "depth.npy", "wb")  # noqa: SIM115 - closed in the finally below
    np.lib.format.write_array_header_1_0(depth, {"descr": np.lib.format.dtype_to_descr(np.dtype(np.float32)),
                                                 "fortran_order": False, "shape": (n, s, s)})
    writer = None
    video = None
    if cfg.video:
        writer = cv2.VideoWriter(
            video_path(tmp / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), float(cfg.fps), (s, s)
        )
        if not writer.isOpened():
            raise InputError(
                "OpenCV could not open an mp4v video writer; pass --no-video to write frames only"
            )
        video = {"file": "video.mp4", "fourcc": "mp4v", "fps": cfg.fps}
    header = depth.tell()
    try:
        frames = render_frames(sim, range(n), threads)
        for i, rgb, dep in progress(frames, desc="simulate", total=n, unit="frame"):
            bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
            if not imwrite(tmp / "frames" / f"{i:06d}.png", bgr):
                raise InputError(f"could not write frame {i} under {tmp}; check disk space and permissions")
            depth.seek(header + i * s * s * 4)
            depth.write(np.ascontiguousarray(dep, dtype=np.float32).tobytes())
            if writer is not None:
                writer.write(bgr)
        depth.flush()
        os.fsync(depth.fileno())
    finally:
        depth.close()
        if writer is not None:
            writer.release()
    np.save(tmp / "cam_from_world.npy", sim.trajectory.cam_from_world.astype(np.float64))
    np.savetxt(tmp / "K.txt", sim.K, fmt="%.12g")
    imwrite(tmp / "fov_mask.png", sim.mask.astype(np.uint8) * 255)
    # meta.json last: its presence (with "complete": true) marks a finished clip.
    (tmp / "meta.json").write_text(json.dumps(_meta(sim, video), indent=2) + "\n")
    return video
