"""`endomix export`: Liu et al.'s ddl layout, COLMAP and hloc, each read back by an independent reader
written here from the layout's documentation (../shared/data/README.md, the sinus sample, hloc's
and COLMAP's formats), never through the project's readers."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

SAMPLE = "sinus-liu/bag_1/_start_004259_end_004629_stride_25_segment_13"


# ---------------------------------------------------------------- an independent reader of the ddl layout


def read_ddl(folder: Path) -> dict:
    """Liu et al.'s layout as ../shared/data/README.md describes it and their trainer reads it."""
    vals = [float(v) for v in (folder / "camera_intrinsics_per_view").read_text().split()]
    assert len(vals) % 4 == 0
    fx, fy, cx, cy = vals[:4]  # f, f, cx, cy (per view; one block in the sample)
    visible = [int(v) for v in (folder / "visible_view_indexes").read_text().split()]
    selected = [int(v) for v in (folder / "selected_indexes").read_text().split()]
    doc = yaml.safe_load((folder / "motion.yaml").read_text())
    poses = doc["poses[]"]
    c2w, pos, quat = [], [], []
    for i in range(len(poses)):
        p, o = poses[f"poses[{i}]"]["position"], poses[f"poses[{i}]"]["orientation"]
        x, y, z, w = o["x"], o["y"], o["z"], o["w"]
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, [p["x"], p["y"], p["z"]]
        c2w.append(T)
        pos.append([p["x"], p["y"], p["z"]])
        quat.append([x, y, z, w])
    lines = (folder / "structure.ply").read_text().split("\n")
    end = lines.index("end_header")
    n_vertex = int(next(ln.split()[2] for ln in lines[:end] if ln.startswith("element vertex")))
    points = np.array([[float(v) for v in ln.split()] for ln in lines[end + 1:end + 1 + n_vertex]]).reshape(-1, 3)
    views: list[list[int]] = []
    for v in (folder / "view_indexes_per_point").read_text().split():
        if int(v) == -1:
            views.append([])
        else:
            views[-1].append(int(v))
    mask = cv2.imread(str(folder / "undistorted_mask.bmp"), cv2.IMREAD_GRAYSCALE)
    return {"K": np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), "intrinsics": vals, "visible": visible,
            "selected": selected, "cam_to_world": np.array(c2w), "positions": np.array(pos),
            "quaternions": np.array(quat), "points": points, "views": views, "mask": mask}


def test_ddl_writers_write_the_sample_back_byte_for_byte(shared_data):
    """Read the authors' sample with the reader above, write it with ours: the same bytes, file by file
    (the YAML header, trailing spaces, number formats, the PLY header with PCL's camera element)."""
    from endomix.labels.sfm import ddl

    folder = shared_data / SAMPLE
    s = read_ddl(folder)
    assert len(s["visible"]) == 35 and len(s["points"]) == 570 and len(s["views"]) == 570
    assert s["intrinsics"] == [677.171, 677.171, 872.127, 471.918]
    ours = {
        ddl.INTRINSICS: ddl.intrinsics_text(s["intrinsics"]),
        ddl.MOTION_YAML: ddl.motion_text(s["positions"], s["quaternions"]),
        ddl.VISIBLE: ddl.indexes_text(s["visible"]),
        ddl.SELECTED: ddl.indexes_text(s["selected"]),
        ddl.STRUCTURE: ddl.structure_text(s["points"]),
        ddl.VIEWS_PER_POINT: ddl.views_per_point_text(s["views"]),
    }
    for name, text in ours.items():
        assert text.encode() == (folder / name).read_bytes(), name
    # the quaternion a pose matrix is written with is the sample's own (w >= 0)
    for T, q in zip(s["cam_to_world"][:5], s["quaternions"][:5], strict=True):
        np.testing.assert_allclose(ddl.quaternion_xyzw(T[:3, :3]), q / np.linalg.norm(q), atol=1e-6)
    assert [ddl.frame_name(v) for v in s["visible"][:2]] == ["00004584.jpg", "00004585.jpg"]
    assert all((folder / ddl.frame_name(v)).is_file() for v in s["visible"])


# ---------------------------------------------------------------- a tiny SfM dataset


FIRST, STEP = 100, 2  # the clip's source frame numbers: 100, 102, ... (a video clipped at half its rate)


@pytest.fixture(scope="module")
def sfm_dataset(tmp_path_factory):
    """24 simulated frames at 128 px, SIFT-seeded SfM with the simulator's K held fixed (a pinhole
    camera), the seed cache kept: (dataset, clip folder, simulation folder)."""
    from endomix.config import override
    from endomix.labels.sfm.build import build_sfm
    from endomix.labels.sfm.config import SfmConfig
    from endomix.simulate.api import simulate
    from endomix.simulate.config import SimulateConfig

    root = tmp_path_factory.mktemp("export")
    sim = root / "sim"
    simulate(sim, SimulateConfig(frames=24, size=128, seed=0, video=False), threads=1)
    clip = root / "clips" / "sim_c0000"
    (clip / "frames").mkdir(parents=True)
    frames = sorted((sim / "frames").glob("*.png"))
    for i, p in enumerate(frames):
        (clip / "frames" / f"{i:06d}.png").write_bytes(p.read_bytes())
    (clip / "fov_mask.png").write_bytes((sim / "fov_mask.png").read_bytes())
    n = len(frames)
    meta = {"schema": "endomix.clip", "schema_version": 1, "clip_id": "sim_c0000", "source": str(sim / "video.mp4"),
            "source_kind": "video", "start_s": FIRST / 60, "end_s": (FIRST + STEP * n) / 60, "fps": 30.0,
            "n_frames": n, "original_size": [128, 128], "size": [128, 128],
            "timestamps_s": [(FIRST + STEP * i) / 60 for i in range(n)],
            "source_frame_indices": [FIRST + STEP * i for i in range(n)], "fov": {"method": "test"}}
    (clip / "clip.json").write_text(json.dumps(meta))
    cfg = override(SfmConfig(refine_tracks=False, complete_tracks=False, domain="sim", seed=0),
                   {"matching.matcher": "sift", "intrinsics.camera": str(sim / "K.txt")})
    build_sfm([clip], root / "sfm", cfg, keep_cache=True)
    return root / "sfm", clip, sim


def _model(dataset: Path):
    from endomix.labels.sfm.colmap import load_model

    return load_model(dataset / "colmap" / "sim_c0000", 128, 128)


def test_export_ddl_values_are_the_model(sfm_dataset, tmp_path):
    from endomix.labels.sfm.export import export_dataset

    dataset, _, _ = sfm_dataset
    index = export_dataset(dataset, "ddl", tmp_path / "ddl")
    (entry,) = index["clips"]
    folder = tmp_path / "ddl" / entry["folder"]
    assert entry["folder"] == f"bag_1/_start_{FIRST:06d}_end_{FIRST + STEP * 23:06d}_stride_{STEP}_segment_0"
    assert json.loads((tmp_path / "ddl" / "export.json").read_text())["format"] == "ddl"
    model = _model(dataset)
    d = read_ddl(folder)
    numbers = [FIRST + STEP * int(f) for f in model.frame_ids]
    assert d["visible"] == numbers == d["selected"]
    assert sorted(p.name for p in folder.glob("0*.jpg")) == [f"{n:08d}.jpg" for n in numbers]
    img = cv2.imread(str(folder / f"{numbers[0]:08d}.jpg"))
    assert img.shape == (128, 128, 3)
    # K: the pinhole camera, pixel centres at integer coordinates (the authors' code rounds projections)
    assert model.camera_model == "PINHOLE" and not model.dist.size
    np.testing.assert_allclose(d["K"], model.K, atol=1e-5)
    np.testing.assert_allclose(d["K"], np.loadtxt(sfm_dataset[2] / "K.txt"), atol=1e-5)
    # poses: camera-to-world, the inverse of the model's cam_from_world
    assert len(d["cam_to_world"]) == len(model.frame_ids)
    np.testing.assert_allclose(d["cam_to_world"], np.linalg.inv(model.cam_from_world), atol=2e-6)
    # points and which views see them
    np.testing.assert_allclose(d["points"], model.points3D, rtol=1e-7, atol=1e-7)
    o = model.track_offsets
    expect = [sorted({FIRST + STEP * int(f) for f in model.track_frames[o[p]:o[p + 1]]}) for p in range(len(o) - 1)]
    assert d["views"] == expect
    # each point projects through the layout's own K and pose where the model projects it (pinhole)
    from endomix.labels.sfm.colmap import project

    world_to_cam = np.linalg.inv(d["cam_to_world"])
    for i in range(0, len(numbers), 5):
        T = world_to_cam[i]
        xc = d["points"] @ T[:3, :3].T + T[:3, 3]
        uv = (xc / xc[:, 2:]) @ d["K"].T
        M = model.cam_from_world[i]
        ref, _ = project(model.points3D @ M[:3, :3].T + M[:3, 3], model.camera_model, model.K, model.dist)
        seen = (xc[:, 2] > 0) & (np.abs(ref - 64).max(1) < 64)  # in front, inside the frame
        assert seen.sum() > 50
        np.testing.assert_allclose(uv[seen, :2], ref[seen], atol=1e-3)
    # the FOV mask: 255 inside, the clip's own
    fov = cv2.imread(str(dataset.parent / "clips" / "sim_c0000" / "fov_mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    assert set(np.unique(d["mask"])) <= {0, 255}
    np.testing.assert_array_equal(d["mask"] > 0, fov)
    # exporting again replaces the folder and leaves no temporary behind
    export_dataset(dataset, "ddl", tmp_path / "ddl")
    assert not list((tmp_path / "ddl").glob(".tmp-*"))


def test_ddl_frame_numbers_fall_back_to_clip_frames_when_source_frames_repeat():
    """A clip at a higher rate than its video repeats source frames: one file per frame needs unique
    numbers, so the clip frame indices name them then."""
    from endomix.labels.sfm.export import SfmClip

    def clip(src):
        return SfmClip("c", Path("s.h5"), np.array([0, 1, 2, 5]), np.eye(3), "PINHOLE", np.zeros(0),
                       np.tile(np.eye(4), (4, 1, 1)), 8, 8, {"source_frame_indices": src}, {})

    assert clip([10, 12, 14, 20]).frame_numbers.tolist() == [10, 12, 14, 20]
    assert clip([10, 10, 11, 13]).frame_numbers.tolist() == [0, 1, 2, 5]
    assert clip([10, 10, 11, 13]).frame_numbers_from == "clip_frame_indices"
    assert clip(None).frame_numbers.tolist() == [0, 1, 2, 5]


def test_ddl_undistortion_maps_send_pinhole_pixels_to_distorted_ones():
    """A distorted camera is exported undistorted: the pinhole pixel of a ray maps to its distorted
    pixel (what the frames are resampled with), and no distortion means no resampling."""
    from endomix.labels.sfm import colmap
    from endomix.labels.sfm.export import undistortion_maps

    K = np.array([[60.0, 0, 63.2], [0, 61.0, 64.1], [0, 0, 1]])
    assert undistortion_maps(K, "SIMPLE_RADIAL", np.array([0.0]), 128, 128) is None
    mx, my = undistortion_maps(K, "SIMPLE_RADIAL", np.array([-0.2]), 128, 128)
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-0.8, 0.8, (50, 2)), np.ones(50)] * rng.uniform(5, 20, (50, 1))
    pin, _ = colmap.project(pts, "PINHOLE", K, np.zeros(0))
    dis, _ = colmap.project(pts, "SIMPLE_RADIAL", K, np.array([-0.2]))
    keep = (pin.min(1) >= 0) & (pin.max(1) <= 127)
    c, r = np.rint(pin[keep]).astype(int).T
    # at the integer pixel nearest the pinhole projection, compare with the distortion of that pixel
    near, _ = colmap.project(np.c_[(c - K[0, 2]) / K[0, 0], (r - K[1, 2]) / K[1, 1], np.ones(len(c))],
                             "SIMPLE_RADIAL", K, np.array([-0.2]))
    np.testing.assert_allclose(np.c_[mx[r, c], my[r, c]], near, atol=1e-3)
    assert np.abs(dis[keep] - pin[keep]).max() > 1  # the distortion is not negligible here


def test_export_colmap_reads_back_with_its_images(sfm_dataset, tmp_path):
    import pycolmap

    from endomix.labels.sfm.export import export_dataset

    dataset, clip, _ = sfm_dataset
    index = export_dataset(dataset, "colmap", tmp_path / "colmap")
    (entry,) = index["clips"]
    folder = tmp_path / "colmap" / "sim_c0000"
    assert entry["images"] == "link" and entry["database"]
    assert {"cameras.bin", "images.bin", "points3D.bin", "database.db"} <= {p.name for p in folder.iterdir()}
    assert (folder / "images").is_symlink() and (folder / "images").resolve() == (clip / "frames").resolve()
    rec = pycolmap.Reconstruction(str(folder))
    assert rec.num_reg_images() == len(_model(dataset).frame_ids)
    assert all((folder / "images" / im.name).is_file() for im in rec.images.values())
    with sqlite3.connect(folder / "database.db") as db:
        assert db.execute("select count(*) from images").fetchone()[0] == 24
    # with the clips gone, the stored registered frames are written instead of a dangling link
    (dataset / "colmap" / "sim_c0000" / "images").rename(dataset / "colmap" / "images.keep")
    try:
        (dataset / "colmap" / "sim_c0000" / "images").symlink_to("../../nowhere")
        export_dataset(dataset, "colmap", tmp_path / "colmap2")
        imgs = tmp_path / "colmap2" / "sim_c0000" / "images"
        assert imgs.is_dir() and not imgs.is_symlink()
        assert sorted(p.name for p in imgs.iterdir()) == sorted(im.name for im in rec.images.values())
    finally:
        (dataset / "colmap" / "sim_c0000" / "images").unlink()
        (dataset / "colmap" / "images.keep").rename(dataset / "colmap" / "sim_c0000" / "images")


def _blob_rows(blob: bytes, rows: int, dtype) -> np.ndarray:
    return np.frombuffer(blob, dtype).reshape(rows, -1)


def test_export_hloc_is_the_seed_in_hlocs_convention(sfm_dataset, tmp_path):
    """hloc keeps pixel centres at integer coordinates (it adds COLMAP's 0.5 when it writes a database):
    features.h5 keypoints + 0.5 are the database's keypoints, and matches0 are its raw matches."""
    from endomix.labels.sfm.export import export_dataset

    dataset, _, _ = sfm_dataset
    index = export_dataset(dataset, "hloc", tmp_path / "hloc")
    (entry,) = index["clips"]
    folder = tmp_path / "hloc" / "sim_c0000"
    assert entry["descriptors"] is False  # SIFT's seed cache keeps no descriptors
    with sqlite3.connect(dataset / "colmap" / "sim_c0000" / "database.db") as db:
        names = dict(db.execute("select image_id, name from images").fetchall())
        kps = {names[i]: _blob_rows(b, r, np.float32)[:, :2] for i, r, _c, b in
               db.execute("select image_id, rows, cols, data from keypoints")}
        raw = {pid: _blob_rows(b, r, np.uint32) for pid, r, b in db.execute("select pair_id, rows, data from matches")
               if r}
    pairs = [ln.split() for ln in (folder / "pairs.txt").read_text().splitlines()]
    with h5py.File(folder / "features.h5", "r") as f, h5py.File(folder / "matches.h5", "r") as m:
        assert sorted(f) == sorted(kps)
        for name in f:
            kp = np.asarray(f[name]["keypoints"])
            assert kp.dtype == np.float32 and kp.shape[1] == 2 and f[name]["scores"].shape == (len(kp),)
            np.testing.assert_array_equal(kp + np.float32(0.5), kps[name])
        assert len(pairs) == entry["pairs"] > 0
        ids = {v: k for k, v in names.items()}
        for n0, n1 in pairs:
            g = m[n0][n1]  # hloc's names_to_pair: "name0/name1", nested groups
            m0 = np.asarray(g["matches0"])
            assert m0.shape == (len(kps[n0]),) and g["matching_scores0"].shape == m0.shape
            i0, i1 = ids[n0], ids[n1]
            a, b = (i0, i1) if i0 < i1 else (i1, i0)
            db_m = raw.get(a * 2147483647 + b, np.zeros((0, 2), np.uint32)).astype(np.int64)
            if i0 > i1:
                db_m = db_m[:, ::-1]
            ours = np.stack([np.flatnonzero(m0 > -1), m0[m0 > -1]], 1)
            assert sorted(map(tuple, ours)) == sorted(map(tuple, db_m))
    assert (folder / "images").resolve() == (dataset.parent / "clips" / "sim_c0000" / "frames").resolve()


def test_export_cli_help_errors_and_json(sfm_dataset, tmp_path):
    from endomix.cli import app

    dataset, _, _ = sfm_dataset
    r = CliRunner().invoke(app, ["export", "--help"])
    assert r.exit_code == 0 and "Example: endomix export" in r.output
    r = CliRunner().invoke(app, ["export", str(dataset), "--format", "nope", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "--format must be one of ddl, colmap, hloc" in r.output
    r = CliRunner().invoke(app, ["export", str(dataset), "--format", "hloc", "--out", str(tmp_path / "h"),
                                 "--cache-dir", str(tmp_path / "none")])
    assert r.exit_code == 2 and "--keep-cache" in r.output
    r = CliRunner().invoke(app, ["export", str(dataset), "--format", "ddl", "--out", str(tmp_path / "d"), "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["clips"][0]["views"] == len(_model(dataset).frame_ids)


def _labels(dataset: Path) -> tuple[np.ndarray, list[np.ndarray]]:
    (shard,) = sorted(dataset.glob("shard-*.h5"))
    with h5py.File(shard, "r") as f:
        (g,) = f["clips"].values()
        pairs, off, corr = g["pairs"][()], g["corr_offsets"][()], g["corr"][()]
    return pairs, [corr[off[i]:off[i + 1]] for i in range(len(pairs))]


def test_ddl_round_trip_through_the_importer_gives_the_same_labels(sfm_dataset, tmp_path):
    """Export to ddl, import with `build-sfm --from-model` (endomix.labels.sfm.from_model): the same
    model (K, poses, points, which views see them) and the same labels within 0.01 px."""
    try:
        from endomix.labels.sfm.from_model import build_from_models
        from endomix.labels.sfm.model_io import read_model
    except ImportError:
        pytest.skip("the SfM model importer (endomix.labels.sfm.model_io / from_model, `build-sfm --from-model`) "
                    "is on branch `import`, not merged here")
    from endomix.config import override
    from endomix.labels.sfm.config import SfmConfig
    from endomix.labels.sfm.export import export_dataset

    dataset, _, sim = sfm_dataset
    (entry,) = export_dataset(dataset, "ddl", tmp_path / "ddl")["clips"]
    folder = tmp_path / "ddl" / entry["folder"]
    ours = _model(dataset)
    imp = read_model(folder, "ddl")
    assert imp.frame_numbers == [FIRST + STEP * int(f) for f in ours.frame_ids]
    m = imp.model
    np.testing.assert_array_equal(m.frame_ids, np.arange(len(ours.frame_ids)))  # here every frame registered
    np.testing.assert_allclose(m.K, ours.K, atol=1e-6)
    np.testing.assert_allclose(m.cam_from_world, ours.cam_from_world, atol=1e-6)
    assert len(m.points3D) == len(ours.points3D)
    np.testing.assert_allclose(m.points3D, ours.points3D, rtol=1e-7, atol=1e-7)
    # the layout keeps which views see a point (a COLMAP track may observe it twice in one view)
    o0, o1 = ours.track_offsets, m.track_offsets
    for p in range(len(ours.points3D)):
        assert sorted(set(ours.track_frames[o0[p]:o0[p + 1]].tolist())) == m.track_frames[o1[p]:o1[p + 1]].tolist()
    cfg = override(SfmConfig(refine_tracks=False, complete_tracks=False, domain="sim", seed=0),
                   {"matching.matcher": "sift", "intrinsics.camera": str(sim / "K.txt")})
    build_from_models([folder], tmp_path / "rt", cfg)
    p0, c0 = _labels(dataset)
    p1, c1 = _labels(tmp_path / "rt")
    np.testing.assert_array_equal(p0, p1)
    assert [len(c) for c in c0] == [len(c) for c in c1]
    assert max(float(np.abs(a - b).max()) for a, b in zip(c0, c1, strict=True)) < 0.01
