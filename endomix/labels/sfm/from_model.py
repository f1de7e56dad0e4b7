"""`build-sfm --from-model`: labels from an existing reconstruction instead of our own SfM.

The model is read by :func:`endomix.labels.sfm.model_io.read_model` (a COLMAP sparse model with its
images, or a sequence in Liu et al.'s ddl layout), scaled to the build's ``--size``
(:func:`~endomix.labels.sfm.model_io.scale_model`) and labelled by the same
:func:`~endomix.labels.sfm.labels.label_model` as a clip we reconstruct ourselves: the same
back-projection, visibility, occlusion, FOV, RANSAC and affine checks and the same pair rule
(``labels.max_gap``), into the same shards (one model per shard). Track refinement and completion are
options (off unless asked for: they move the reference's observations and points); the reference's
camera is held fixed in their bundle adjustment. The provenance says which model the labels came from
(``provenance["imported_model"]``, with the SHA-256 of its files).
"""

from __future__ import annotations

import logging
import re
import time
from pathlib import Path
from typing import Any

import numpy as np

from endomix.config import to_dict
from endomix.errors import InputError
from endomix.geometry import erode_mask
from endomix.labels.sfm.config import SfmConfig
from endomix.labels.sfm.model_io import ImportedModel, read_model, scale_model
from endomix.labels.sfm.pipeline import ClipResult

log = logging.getLogger(__name__)


def clip_id_of(path: str | Path) -> str:
    """A clip id for a model folder: its name (with its parent's for COLMAP's ``sparse/0``), made safe."""
    p = Path(path).resolve()
    name = p.name
    if name.isdigit() or name in ("sparse", "model"):
        name = f"{p.parent.name}_{name}" if name.isdigit() else p.parent.name
    if len(name.strip("_")) == 0 or name.startswith("_"):
        name = f"{p.parent.name}{name}"
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") or "model"


def read_frames(imported: ImportedModel, size: int | str | None) -> tuple[list[np.ndarray], tuple[int, int]]:
    """Every frame of the sequence (by frame index) as RGB, resized to ``size`` (docs/conventions.md,
    ``--size``) as ``endomix clip`` resizes; a frame of another size than the model's camera is refused."""
    from endomix.imagefiles import imread
    from endomix.ingest.clips.config import output_size
    from endomix.ingest.clips.write import _resize
    from endomix.ingest.decode import to_rgb

    m = imported.model
    out_wh = output_size((m.width, m.height), size)
    frames = []
    for i in range(len(imported.frames)):
        f = imported.frames[i]
        img = imread(f)
        if img is None:
            raise InputError(f"{f}: cannot read it as an image")
        if img.shape[:2] != (m.height, m.width):
            raise InputError(f"{f}: the image is {img.shape[1]}x{img.shape[0]} but the model's camera is "
                             f"{m.width}x{m.height}; pass the model's own images")
        frames.append(_resize(to_rgb(img, True), out_wh))
    return frames, out_wh


def import_clip(imported: ImportedModel, cfg: SfmConfig, size: int | str | None, seed: int = 0,
                rng: np.random.Generator | None = None, clip_id: str | None = None) -> ClipResult:
    """Label one imported model: frames resized to ``size``, the model scaled with them, then
    (optionally) track refinement and completion, then :func:`label_model`. Raises InputError when no
    pair keeps enough labels."""
    from endomix.ingest.fov import read_mask
    from endomix.labels.sfm.intrinsics import focal_prior
    from endomix.labels.sfm.labels import label_model
    from endomix.shards.format import ClipRecord

    t0 = time.perf_counter()
    prov_in = imported.provenance
    cid = clip_id or clip_id_of(prov_in.get("path", "model"))
    frames, (w, h) = read_frames(imported, size)
    mask_file = cfg.mask or (str(imported.mask) if imported.mask is not None else None)
    mask = read_mask(mask_file, w, h) if mask_file is not None else np.ones((h, w), bool)
    model = scale_model(imported.model, w, h)
    t1 = time.perf_counter()
    eroded = erode_mask(mask, cfg.mask_erode_px)
    refinement = completion = None
    if cfg.refine_tracks:
        from endomix.labels.sfm.refine import refine_model

        model, refinement = refine_model(model, frames, eroded, cfg.refine, True, None, cfg.labels.threads,
                                         cfg.device)
    if cfg.complete_tracks:
        from endomix.labels.sfm.complete import complete_model

        model, completion = complete_model(model, frames, eroded, cfg.complete, cfg.refine, cfg.labels, True, None,
                                           cfg.device)
    labels = label_model(model, eroded, cfg.labels, seed, rng)
    t2 = time.perf_counter()
    if len(labels.pairs) == 0:
        raise InputError(f"{prov_in.get('path')}: {len(model.frame_ids)} posed frames but no pair kept >= "
                         f"{cfg.labels.min_corr_per_pair} correspondences after the visibility, occlusion and RANSAC "
                         "checks")
    log.info("%s: imported %s model, %d frames, %d points; read %.1f s, tracks and labels %.1f s", cid,
             prov_in.get("format"), len(model.frame_ids), len(model.points3D), t1 - t0, t2 - t1)
    n_reg, n_all = int(len(model.frame_ids)), len(frames)
    prior = focal_prior(mask, cfg.intrinsics.fov_deg)
    intrinsics = {"prior": prior.to_dict(), "policy": "imported", "reasons": [], "suspect": False,
                  "focal": float(model.K[0, 0]), "status": "imported", "camera_source": "imported"}
    quality = {
        "frames_total": n_all, "registered_frames": n_reg, "registered_ratio": n_reg / n_all,
        "points3D": int(len(model.points3D)), "mean_reprojection_error": model.mean_reprojection_error,
        "models_found": 1, "mapping_attempts": 0, "init_focal_factor": 0.0,
        "intrinsics": intrinsics,
        **({"track_refinement": refinement} if refinement is not None else {}),
        **({"track_completion": completion} if completion is not None else {}),
        **labels.stats,
    }
    scale = {"sx": w / imported.model.width, "sy": h / imported.model.height}
    numbers = imported.frame_numbers
    provenance = {
        "clip": {"clip_id": cid, "source": prov_in.get("path"), "source_kind": f"model:{prov_in.get('format')}",
                 "start_s": None, "end_s": None, "fps": None, "n_frames": n_all,
                 "original_size": [imported.model.width, imported.model.height], "size": [w, h], "fov": None},
        "source_frame_indices": [int(i) for i in model.frame_ids],
        "source_frame_numbers": [int(numbers[i]) for i in model.frame_ids] if numbers else None,
        "frame_ids": "frame indices of the registered frames in the imported sequence",
        "imported_model": {**prov_in, "scale": scale},
        "matcher": None,
        "camera": {"spec": "imported", "model": model.camera_model, "colmap_params": model.camera_params.tolist(),
                   "dist": model.dist.tolist(), "fixed": True, "model_used": model.camera_model,
                   "status": "imported", "source": "imported", "mask": mask_file},
        "options": to_dict(cfg),
        "seed": int(seed),
    }
    rec = ClipRecord(
        clip_id=cid, domain=cfg.domain, label_type="sfm", frames=[frames[i] for i in model.frame_ids],
        fov_masks=[mask] * n_reg, pairs=labels.pairs, correspondences=labels.correspondences,
        corr_quality=labels.quality, K=model.K, camera_model=model.camera_model, distortion=model.dist,
        cam_from_world=model.cam_from_world, frame_ids=model.frame_ids.astype(np.int64),
        source=str(prov_in.get("path", "")), provenance=provenance, quality=quality,
    )
    return ClipResult(rec, model, labels, {"read": t1 - t0, "labelling": t2 - t1})


def produce_imported(unit: dict[str, Any], rng: np.random.Generator, config: dict[str, Any]) -> list:
    """The builder's producer: one model folder in, one ClipRecord out (or InputError with the reason)."""
    seed = int(rng.integers(0, 2**31 - 1))
    imported = read_model(unit["path"], unit["format"], unit.get("images"))
    return [import_clip(imported, config["sfm"], config["size"], seed, rng, unit["id"]).record]


def build_from_models(models: list[str | Path], out: str | Path, cfg: SfmConfig, size: int | str | None = None,
                      fmt: str = "auto", images: str | Path | None = None, executor=None) -> dict[str, Any]:
    """Build an SfM-labelled dataset from existing reconstructions (one shard each); returns the manifest.

    Each model is read once here, so a bad one fails before the build with one line naming its file;
    the units carry the SHA-256 of the model's files, so a changed model is a different build.
    """
    from endomix.labels.sfm.build import upgrade_flat_build_key
    from endomix.labels.sfm.intrinsics import record_intrinsics
    from endomix.shards.builder import BuildSpec, build_dataset

    if images is not None and len(models) > 1:
        raise InputError("--images names the image folder of one model; pass one --from-model with it")
    units = []
    for mp in models:
        imp = read_model(mp, fmt, images)
        units.append({"id": clip_id_of(mp), "path": str(Path(mp).resolve()), "format": imp.provenance["format"],
                      "images": str(Path(images).resolve()) if images is not None else None,
                      "files": imp.provenance["files"]})
    ids = [u["id"] for u in units]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise InputError(f"two models would be clip {dup!r}; pass each model once (or rename a folder)")
    spec = BuildSpec(command="build-sfm --from-model", config={**to_dict(cfg), "size": size}, seed=cfg.seed,
                     units_per_shard=1, encoding="png")
    upgrade_flat_build_key(Path(out), spec.config)  # a resumed build of before the config was nested
    man = build_dataset(out, units, produce_imported, {"sfm": cfg, "size": size}, spec, executor,
                        extra_manifest={"imported_models": [{"clip": u["id"], "path": u["path"],
                                                             "format": u["format"], "files": u["files"]}
                                                            for u in units]})
    return record_intrinsics(Path(out), man)
