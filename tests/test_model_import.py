"""Labels from an existing reconstruction (`build-sfm --from-model`) and the audit against a reference
(`audit --gt-format ddl|colmap`), on the real sinus sample in Liu et al.'s layout (../shared/data)."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from endomix.errors import InputError
from endomix.labels.sfm.config import SfmConfig
from endomix.labels.sfm.model_io import read_model, read_motion_yaml, scale_model

SEQ = "sinus-liu/bag_1/_start_004259_end_004629_stride_25_segment_13"
TEXT_FILES = ("camera_intrinsics_per_view", "motion.yaml", "visible_view_indexes", "selected_indexes",
              "structure.ply", "view_indexes_per_point", "undistorted_mask.bmp")


@pytest.fixture(scope="module")
def seq(shared_data: Path) -> Path:
    p = shared_data / SEQ
    if not p.is_dir():
        pytest.skip(f"sinus sample not found at {p}")
    return p


@pytest.fixture(scope="module")
def ref(seq: Path):
    return read_model(seq)


def _copy_seq(seq: Path, dst: Path, skip_frame: str | None = None) -> Path:
    """The sample's text files copied, its frames linked (read in place)."""
    dst.mkdir()
    for f in TEXT_FILES:
        shutil.copyfile(seq / f, dst / f)
    for f in sorted(seq.glob("*.jpg")):
        if f.name != skip_frame:
            (dst / f.name).symlink_to(f)
    return dst


def test_read_ddl_counts_and_layout_projection(seq: Path, ref) -> None:
    m = ref.model
    assert ref.provenance["format"] == "ddl" and ref.provenance["observations"] == "projected"
    assert (m.width, m.height) == (1920, 1080) and m.camera_model == "PINHOLE" and len(m.dist) == 0
    np.testing.assert_allclose(m.K, [[677.171, 0, 872.127], [0, 677.171, 471.918], [0, 0, 1]])
    assert len(ref.frames) == 35 and list(m.frame_ids) == list(range(35))
    assert ref.frame_numbers == list(range(4584, 4619))
    assert len(m.points3D) == 570 and len(m.track_frames) == 6585  # every point seen by >= 2 views
    assert ref.mask == seq / "undistorted_mask.bmp"
    # motion.yaml is camera-to-world: ours is its inverse
    c2w = read_motion_yaml(seq / "motion.yaml")
    np.testing.assert_allclose(m.cam_from_world @ c2w, np.tile(np.eye(4), (35, 1, 1)), atol=1e-9)
    # the observations are the layout's projection K [R|t] X (Liu et al.'s code), written out here
    o = m.track_offsets
    for p in (0, 100, 569):
        for j in range(o[p], o[p + 1]):
            T = np.linalg.inv(c2w[int(m.track_frames[j])])
            x = m.K @ (T[:3, :3] @ m.points3D[p] + T[:3, 3])
            np.testing.assert_allclose(m.track_xy[j], x[:2] / x[2], atol=1e-3)
    # ... in front of the cameras and inside the valid-region mask, for every observation
    mask = cv2.imread(str(ref.mask), cv2.IMREAD_GRAYSCALE) > 127
    c, r = np.rint(m.track_xy).astype(int).T
    assert mask[r, c].all()


def test_scale_model_pixel_centres(ref) -> None:
    s = scale_model(ref.model, 240, 135)
    f = 240 / 1920
    np.testing.assert_allclose(s.K[0], [677.171 * f, 0, (872.127 + 0.5) * f - 0.5])
    np.testing.assert_allclose(s.track_xy, (ref.model.track_xy + 0.5) * f - 0.5, atol=1e-4)
    # COLMAP's parameter vector keeps its +0.5 principal point
    np.testing.assert_allclose(s.camera_params, [677.171 * f, 677.171 * f, (872.127 + 0.5) * f, (471.918 + 0.5) * f])


@pytest.fixture(scope="module")
def built(seq: Path, tmp_path_factory) -> Path:
    from endomix.labels.sfm.from_model import build_from_models

    out = tmp_path_factory.mktemp("imp") / "ds"
    cfg = replace(SfmConfig(), refine_tracks=False, complete_tracks=False)
    build_from_models([seq], out, cfg, size=240)
    return out


def test_build_from_ddl_model(built: Path, seq: Path, ref) -> None:
    man = json.loads((built / "manifest.json").read_text())
    assert man["command"] == "build-sfm --from-model" and man["totals"]["frames"] == 35
    assert man["imported_models"][0]["format"] == "ddl"
    assert man["intrinsics"][man["imported_models"][0]["clip"]]["status"] == "imported"
    with h5py.File(built / "shard-00000.h5") as f:
        g = f["clips"][next(iter(f["clips"]))]
        pairs, off, corr = g["pairs"][()], g["corr_offsets"][()], g["corr"][()]
        prov, quality = json.loads(g.attrs["provenance"]), json.loads(g.attrs["quality"])
        K, T = g["K"][0], g["cam_from_world"][()]
        assert (g.attrs["width"], g.attrs["height"]) == (240, 135)
        res_s = g["corr_quality"]["residual_s_px"][()]
    # every registered pair up to max_gap 20 is labelled: 35 * 20 - 20 * 21 / 2 = 490
    assert len(pairs) == 490 and np.diff(off).min() >= 50
    assert 120_000 < len(corr) < 200_000
    assert prov["imported_model"]["format"] == "ddl" and "motion.yaml" in prov["imported_model"]["files"]
    assert prov["source_frame_numbers"] == list(range(4584, 4619))
    assert quality["ransac_keep_ratio"] == 1.0  # exact projections of one model: every label is an inlier
    # values: inside the frames, the camera scaled by 1/8 with the pixel-centre rule, poses unchanged
    assert corr[:, [0, 2]].min() >= -0.5 and corr[:, [0, 2]].max() <= 239.5
    assert corr[:, [1, 3]].min() >= -0.5 and corr[:, [1, 3]].max() <= 134.5
    np.testing.assert_allclose(K[0, 2], (872.127 + 0.5) / 8 - 0.5)
    np.testing.assert_allclose(T, ref.model.cam_from_world)
    # a label's source point is the scaled reference observation (observed ones: residual 0)
    assert np.nanmax(res_s) < 1e-3


def test_audit_against_ddl_reference(built: Path, seq: Path) -> None:
    from endomix.report.audit import audit_against_reference

    s = audit_against_reference(built, [seq], "ddl")
    c = s["clips"][0]
    assert c["registered_both"] == 35 and c["registered_both_ratio"] == 1.0
    assert abs(c["focal_rel_err"]) < 1e-6 and c["alignment"]["ate_rmse"] < 1e-9
    assert c["pairs_checked"] == 490 and [g["gap"] for g in c["by_gap"]] == ["1-5", "6-10", "11-20"]
    # the reference's own labels: what is left is the local affine interpolation (the check's floor)
    assert c["full_px"]["median"] < 0.5 and c["full_px"]["within_3px"] > 0.95
    assert c["clip_px"]["median"] < 0.1
    assert c["floor"]["reference_reprojection_median_px"] is None and "not available" in c["floor"][
        "reference_reprojection_note"]
    assert 0 < c["floor"]["affine_fit_residual_median_full_px"] < 1


def _colmap_copy(ref, tmp: Path) -> tuple[Path, Path]:
    """The reference at 240 px written as a COLMAP text model, with its 240 px frames as PNGs."""
    from endomix.labels.sfm.colmap import _from_numpy

    m = scale_model(ref.model, 240, 135)
    rec = _from_numpy(m, m.track_xy, np.ones(len(m.track_xy), bool))
    model_dir, img_dir = tmp / "sparse" / "0", tmp / "images"
    model_dir.mkdir(parents=True)
    img_dir.mkdir()
    rec.write_text(str(model_dir))
    for i in m.frame_ids:
        img = cv2.resize(cv2.imread(str(ref.frames[int(i)])), (240, 135), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(img_dir / f"{int(i):06d}.png"), img)
    return model_dir, img_dir


def test_read_colmap_model_round_trip(ref, tmp_path: Path) -> None:
    model_dir, img_dir = _colmap_copy(ref, tmp_path)
    imp = read_model(model_dir)  # auto: colmap; images/ two levels up
    m, s = imp.model, scale_model(ref.model, 240, 135)
    assert imp.provenance["format"] == "colmap" and imp.frames[0] == img_dir / "000000.png"
    np.testing.assert_allclose(m.K, s.K, atol=1e-9)
    np.testing.assert_allclose(m.cam_from_world, s.cam_from_world, atol=1e-9)
    assert len(m.points3D) == 570
    np.testing.assert_allclose(np.sort(m.track_xy, axis=0), np.sort(s.track_xy, axis=0), atol=1e-3)
    assert imp.provenance["reprojection_error_median_px"] < 1e-3  # the floor: its own points


def test_bad_colmap_models(ref, tmp_path: Path) -> None:
    model_dir, img_dir = _colmap_copy(ref, tmp_path)
    (img_dir / "000007.png").unlink()
    with pytest.raises(InputError, match=r"images\.txt: image 000007\.png is not in"):
        read_model(model_dir)
    cams = model_dir / "cameras.txt"
    lines = cams.read_text().splitlines()
    lines[-1] = lines[-1].replace("PINHOLE", "OPENCV_FISHEYE") + " 0 0 0 0"
    cams.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"cameras\.txt: camera model OPENCV_FISHEYE is not supported"):
        read_model(model_dir, "colmap", img_dir)


def test_bad_ddl_missing_image(seq: Path, tmp_path: Path) -> None:
    d = _copy_seq(seq, tmp_path / "s", skip_frame="00004590.jpg")
    with pytest.raises(InputError, match=r"visible_view_indexes: frame 4590 has no image"):
        read_model(d, "ddl")


def test_bad_ddl_camera(seq: Path, tmp_path: Path) -> None:
    d = _copy_seq(seq, tmp_path / "s")
    (d / "camera_intrinsics_per_view").write_text("677.171\n677.171\n872.127\n471.918\n700\n700\n872.127\n471.918\n")
    with pytest.raises(InputError, match=r"camera_intrinsics_per_view: the views have different intrinsics"):
        read_model(d)
    (d / "camera_intrinsics_per_view").write_text("677.171\n677.171\n5000\n471.918\n")
    with pytest.raises(InputError, match=r"camera_intrinsics_per_view: .*unsupported camera"):
        read_model(d)


def test_bad_ddl_poses(seq: Path, tmp_path: Path) -> None:
    d = _copy_seq(seq, tmp_path / "s")
    text = (seq / "motion.yaml").read_text()
    zero_q = text.replace("w: 0.999953", "w: 0", 1).replace("x: -0.00611909", "x: 0", 1)
    zero_q = zero_q.replace("y: -0.00621949", "y: 0", 1).replace("z: 0.00426356", "z: 0", 1)
    (d / "motion.yaml").write_text(zero_q)
    with pytest.raises(InputError, match=r"motion\.yaml: poses\[0\] has an orientation of norm 0"):
        read_model(d)
    # every camera at one centre: no baseline
    import re

    same = re.sub(r"(position: \n\s+x: )\S+(\n\s+y: )\S+(\n\s+z: )\S+", r"\g<1>0\g<2>0\g<3>0", text)
    (d / "motion.yaml").write_text(same)
    with pytest.raises(InputError, match=r"motion\.yaml: every camera is at the same centre"):
        read_model(d)
    (d / "motion.yaml").write_text("header: \n  seq: 0\n")
    with pytest.raises(InputError, match=r"motion\.yaml: no poses"):
        read_model(d)


def test_cli_from_model_refuses_mapping_options(seq: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from endomix.cli import app

    res = CliRunner().invoke(app, ["build-sfm", "--from-model", str(seq), "--matcher", "sift", "--out",
                                   str(tmp_path / "o")])
    assert res.exit_code == 2 and "--matcher: mapping options" in res.output
    res = CliRunner().invoke(app, ["build-sfm", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "--from-model" in res.output


def test_adjusted_model_read_back_equals_a_full_read(ref) -> None:
    """Bundle adjustment reads its result back from the tracks it put in (``_read_adjusted``), not
    observation by observation: the same model as ``_to_numpy``, after an adjustment, with some
    observations left out and some points deleted; and the exported point colours are each point's
    mean pixel, as counted observation by observation."""
    import pycolmap

    from endomix.labels.sfm.colmap.adjust import _adjust
    from endomix.labels.sfm.colmap.model import _from_numpy, _read_adjusted, _to_numpy, point_colours

    m = scale_model(ref.model, 240, 135)
    rng = np.random.default_rng(0)
    xy = (m.track_xy + rng.normal(0, 0.3, m.track_xy.shape)).astype(np.float32)
    keep = rng.random(len(xy)) > 0.15
    rec = _from_numpy(m, xy, keep)
    opts = pycolmap.BundleAdjustmentOptions()
    opts.print_summary = False
    opts.ceres.solver_options.num_threads = 1
    opts.ceres.solver_options.max_num_iterations = 5
    _adjust(rec, opts)
    for pid in sorted(rec.points3D)[::9]:
        rec.delete_point3D(pid)
    a = _read_adjusted(rec, m, xy, keep)
    b = _to_numpy(rec, {int(f) + 1: int(f) for f in m.frame_ids}, m.width, m.height, num_models=1)
    assert 400 < len(a.points3D) < 570
    for k in a.__dataclass_fields__:
        x, y = getattr(a, k), getattr(b, k)
        assert np.array_equal(x, y) and (not isinstance(x, np.ndarray) or x.dtype == y.dtype), k

    frames = {int(f): cv2.resize(cv2.imread(str(ref.frames[int(f)])), (240, 135)) for f in m.frame_ids}
    col, ok = point_colours(a, frames)
    tp = a.track_point
    for p in range(0, len(a.points3D), 17):
        px = [frames[int(f)][int(round(float(v[1]))), int(round(float(v[0])))]
              for f, v in zip(a.track_frames[tp == p], a.track_xy[tp == p], strict=True)
              if 0 <= round(float(v[0])) < 240 and 0 <= round(float(v[1])) < 135]
        assert ok[p] == bool(px)
        if px:
            assert np.array_equal(col[p], np.clip(np.rint(np.mean(px, axis=0)), 0, 255).astype(np.uint8)), p
