"""The procedural endoscope: exact, self-consistent ground truth, determinism, inputs, looks."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from endomix import geometry as G
from endomix.cli.simulate import register
from endomix.config import load_config
from endomix.errors import InputError
from endomix.simulate import SimulateConfig, build, load_ground_truth, make_trajectory, render_frame, simulate
from endomix.simulate.api import _rng
from endomix.simulate.render import raycast
from endomix.simulate.scene import make_lumen

SMALL = SimulateConfig(frames=25, size=96, seed=0, scene="colon")


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "colon"
    simulate(out, SMALL, threads=2)
    return out


def _cli_app() -> typer.Typer:
    app = typer.Typer()

    @app.callback()
    def main() -> None:  # keeps "simulate" a sub-command, as in the real app
        pass

    register(app)
    return app


def test_layout_and_loader(clip):
    gt = load_ground_truth(clip)
    assert gt.depth.shape == (25, 96, 96) and gt.depth.dtype == np.float32
    assert gt.cam_from_world.shape == (25, 4, 4) and gt.cam_from_world.dtype == np.float64
    assert gt.fov_mask.shape == (96, 96) and gt.fov_mask.dtype == bool
    assert len(gt.frame_paths) == 25 and all(p.is_file() for p in gt.frame_paths)
    assert (clip / "video.mp4").stat().st_size > 1000
    cap = cv2.VideoCapture(str(clip / "video.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 25
    meta = json.loads((clip / "meta.json").read_text())
    assert meta["complete"] is True and meta["units"] == "mm" and meta["n_frames"] == 25
    assert np.allclose(np.array(meta["K"]), gt.K)
    # Rigid poses; depth positive exactly inside the FOV (every in-FOV ray meets the wall here).
    R = gt.cam_from_world[:, :3, :3]
    assert np.allclose(R @ np.transpose(R, (0, 2, 1)), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert (gt.depth[:, ~gt.fov_mask] == 0).all()
    assert (gt.depth[:, gt.fov_mask] > 0).mean() > 0.99
    # No temporary folders left beside the output.
    assert [p.name for p in clip.parent.iterdir()] == ["colon"]


def test_depth_reprojects_between_frames(clip):
    """Depth of frame i sent into frame i+k by the poses matches frame i+k's own depth."""
    gt = load_ground_truth(clip)
    rng = np.random.default_rng(0)
    for i, k in [(0, 1), (0, 5), (3, 10), (0, 20), (4, 20)]:
        j = i + k
        ys, xs = np.nonzero(gt.depth[i] > 0)
        sel = rng.choice(len(xs), 3000, replace=False)
        xy = np.stack([xs[sel], ys[sel]], 1).astype(np.float64)
        pts = G.backproject(xy, gt.depth[i][ys[sel], xs[sel]], gt.K)
        uv, z = G.project(G.transform(G.relative_pose(gt.cam_from_world[i], gt.cam_from_world[j]), pts), gt.K)
        # Bilinear lookup only where all four neighbours are on the wall (no FOV-edge blending).
        valid = (gt.depth[j] > 0).astype(np.float64)
        ok = (z > 0) & (G.bilinear_sample(valid, uv) > 0.999)
        dj = G.bilinear_sample(gt.depth[j].astype(np.float64), uv[ok])
        rel = np.abs(dj - z[ok]) / z[ok]
        assert ok.sum() > 150, (i, j, ok.sum())
        assert np.median(rel) < 0.005, (i, j, np.median(rel))
        # Away from occlusion edges the agreement is far better than the 0.5% bound.
        assert np.percentile(rel, 75) < 0.005, (i, j, np.percentile(rel, 75))


def test_raycast_is_exact_first_hit():
    """Hits lie on the analytic wall (|g| < 1e-9 mm) and are the first crossing along each ray."""
    cfg = SimulateConfig(frames=5, size=48, scene="colon")
    sim = build(cfg)
    T = sim.trajectory.cam_from_world[2]
    centre = -T[:3, :3].T @ T[:3, 3]
    dirs = sim.rays @ T[:3, :3]
    t, surf = raycast(sim.lumen, centre, dirs, sim.t_max)
    assert np.isfinite(t).mean() > 0.98
    hit = np.isfinite(t)
    p = centre[None, :] + t[hit, None] * dirs[hit]
    assert np.abs(sim.lumen.g(p[:, 0], p[:, 1], p[:, 2])).max() < 1e-9
    assert np.abs(surf["g"]).max() < 1e-5
    # Brute force: first sign change of g on a 0.01 mm grid along 200 rays.
    rng = np.random.default_rng(1)
    idx = rng.choice(np.flatnonzero(np.isfinite(t)), 200, replace=False)
    ts = np.arange(0.0, sim.t_max, 0.01)
    agree = 0
    for r in idx:
        p = centre[None, :] + ts[:, None] * dirs[r][None, :]
        first = ts[np.argmax(sim.lumen.g(p[:, 0], p[:, 1], p[:, 2]) > 0)]
        agree += abs(first - t[r]) < 0.011
    assert agree >= 198


def test_same_seed_same_bytes_other_seed_differs(clip, tmp_path):
    again = tmp_path / "again"
    simulate(again, SMALL, threads=1)  # one thread: the output must not depend on the thread count
    for name in ("depth.npy", "cam_from_world.npy", "K.txt", "fov_mask.png", "meta.json", "video.mp4"):
        assert (clip / name).read_bytes() == (again / name).read_bytes(), name
    for a, b in zip(sorted((clip / "frames").iterdir()), sorted((again / "frames").iterdir()), strict=True):
        assert a.read_bytes() == b.read_bytes(), a.name
    other = build(SimulateConfig(frames=2, size=48, seed=1))
    base = build(SimulateConfig(frames=2, size=48, seed=0))
    rgb1, d1 = render_frame(other, 1)
    rgb0, d0 = render_frame(base, 1)
    assert not np.array_equal(rgb0, rgb1) and not np.array_equal(d0, d1)
    assert not np.allclose(other.trajectory.cam_from_world, base.trajectory.cam_from_world)


def test_fov_mask_and_intrinsics(clip):
    gt = load_ground_truth(clip)
    m = gt.fov_mask
    assert not m[0, 0] and not m[0, -1] and not m[-1, 0] and not m[-1, -1]
    assert m[48, 48] and m[48, 3] and m[3, 48]
    r = json.loads((clip / "meta.json").read_text())["fov"]["radius_px"]
    assert abs(m.sum() - np.pi * r * r) / (np.pi * r * r) < 0.03
    K = gt.K
    assert K[0, 0] == K[1, 1] > 0 and K[0, 1] == 0 and np.array_equal(K[2], [0, 0, 1])
    assert K[0, 2] == K[1, 2] == (96 - 1) / 2
    # fov_deg is the angle across the circle: the ray to the circle's edge is fov/2 off-axis.
    assert np.degrees(np.arctan(r / K[0, 0])) == pytest.approx(SMALL.fov_deg / 2)
    img = gt.image(0)
    assert (img[~m] == 0).all()


def test_trajectory_rotates_up_to_the_limit_and_moves_modestly():
    lumen = make_lumen("colon", 15.0, _rng(0, 0), (-70.0, 330.0))
    for seed in range(4):
        full = make_trajectory(lumen, 150, 30.0, 18.0, 70.0, _rng(seed, 2))
        s = full.summary
        assert 0.75 * 70.0 - 1e-6 <= s["rotation_max_deg"] <= 70.0 + 1e-6
        assert s["rotation_max_deg"] > 20.0
        assert 0.3 <= s["step_mm_mean"] <= 1.0 and s["step_mm_max"] < 1.2
        assert s["min_wall_margin_mm"] > 0.3 * 15.0
        short = make_trajectory(lumen, 25, 30.0, 18.0, 70.0, _rng(seed, 2))
        np.testing.assert_allclose(short.cam_from_world, full.cam_from_world[:25], atol=1e-12)
        assert short.summary["rotation_max_deg"] < s["rotation_max_deg"]
    capped = make_trajectory(lumen, 150, 30.0, 18.0, 30.0, _rng(0, 2))
    assert capped.summary["rotation_max_deg"] <= 30.0 + 1e-6
    # Smooth: no frame-to-frame jump in rotation.
    R = full.cam_from_world[:, :3, :3]
    steps = [G.rotation_angle_deg(R[i + 1] @ R[i].T) for i in range(149)]
    assert max(steps) < 3.0


def test_frames_look_like_endoscopy():
    for scene in ("colon", "bronchus"):
        sim = build(SimulateConfig(frames=3, size=96, scene=scene))
        rgb, depth = render_frame(sim, 0)
        inside = rgb[sim.mask].astype(np.float64)
        r, g, b = inside.mean(axis=0)
        assert r > g > b * 0.9 and r > 90, (scene, r, g, b)  # pinkish red
        # The far lumen is dark, the near wall bright; some glints saturate.
        far = rgb[(depth > np.percentile(depth[depth > 0], 98))].mean()
        near = rgb[(depth > 0) & (depth < np.percentile(depth[depth > 0], 30))].mean()
        assert far < 0.35 * near, (scene, far, near)
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        assert cv2.Laplacian(grey, cv2.CV_64F)[sim.mask].std() > 5  # textured, not flat


def test_bad_inputs_are_one_line_errors(tmp_path, clip):
    with pytest.raises(InputError, match="size"):
        SimulateConfig(size=0).validate()
    with pytest.raises(InputError, match="frames"):
        load_config(SimulateConfig, None, {"frames": 0})
    with pytest.raises(InputError, match="scene"):
        load_config(SimulateConfig, None, {"scene": "stomach"})
    with pytest.raises(InputError, match="already exists"):
        simulate(clip, SMALL)
    runner = CliRunner()
    res = runner.invoke(_cli_app(), ["simulate", "--out", str(tmp_path / "x"), "--frames", "0"])
    assert res.exit_code == 2
    err = res.stderr if hasattr(res, "stderr") else res.output
    assert err.strip().startswith("error:") and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()
    # Loader: missing folder, missing file, misshaped arrays.
    with pytest.raises(InputError, match="not found"):
        load_ground_truth(tmp_path / "nothing")
    bad = tmp_path / "bad"
    bad.mkdir()
    for name in ("depth.npy", "cam_from_world.npy", "K.txt", "fov_mask.png", "meta.json"):
        (bad / name).write_bytes((clip / name).read_bytes())
    (bad / "frames").mkdir()
    for p in sorted((clip / "frames").iterdir()):
        (bad / "frames" / p.name).write_bytes(p.read_bytes())
    assert load_ground_truth(bad).n_frames == 25
    np.save(bad / "cam_from_world.npy", np.zeros((24, 4, 4)))
    with pytest.raises(InputError, match="cam_from_world"):
        load_ground_truth(bad)
    np.save(bad / "cam_from_world.npy", np.zeros((25, 4, 4)))
    np.savetxt(bad / "K.txt", np.eye(4))
    with pytest.raises(InputError, match="K.txt"):
        load_ground_truth(bad)
    np.savetxt(bad / "K.txt", np.eye(3))
    (bad / "frames" / "000024.png").unlink()
    with pytest.raises(InputError, match="frames"):
        load_ground_truth(bad)
    (bad / "meta.json").unlink()
    with pytest.raises(InputError, match="meta.json"):
        load_ground_truth(bad)


def test_config_file_and_flag_override(tmp_path):
    recipe = tmp_path / "sim.toml"
    recipe.write_text('[simulate]\nframes = 2\nsize = 32\nscene = "bronchus"\nvideo = false\n')
    out = tmp_path / "b"
    res = CliRunner().invoke(
        _cli_app(), ["simulate", "--out", str(out), "--config", str(recipe), "--size", "40", "--json", "-q"]
    )
    assert res.exit_code == 0, res.output
    meta = json.loads((out / "meta.json").read_text())
    assert meta["size"] == [40, 40] and meta["n_frames"] == 2 and meta["scene"] == "bronchus"
    assert not (out / "video.mp4").exists() and meta["video"] is None
    assert json.loads(res.stdout)["frames"] == 2
    recipe.write_text("[simulate]\nframez = 2\n")
    res = CliRunner().invoke(_cli_app(), ["simulate", "--out", str(tmp_path / "c"), "--config", str(recipe)])
    assert res.exit_code == 2


def test_overwrite_replaces_only_what_simulate_wrote(tmp_path):
    tiny = SimulateConfig(frames=2, size=32, seed=0, scene="colon", video=False)
    mine = tmp_path / "notes"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    with pytest.raises(InputError, match="not written by endomix simulate"):
        simulate(mine, tiny, overwrite=True)
    assert (mine / "thesis.tex").read_text() == "years of work"
    out = tmp_path / "sim"
    simulate(out, tiny)
    assert (out / ".endomix-simulate").is_file()
    simulate(out, tiny, overwrite=True)  # its own output is replaced
    (out / "frames" / "keep.txt").write_text("a note")
    with pytest.raises(InputError, match=r"holds files endomix simulate did not write \(frames/keep.txt\)"):
        simulate(out, tiny, overwrite=True)
    assert (out / "frames" / "keep.txt").is_file()
    res = CliRunner().invoke(_cli_app(), ["simulate", "--out", str(mine), "--frames", "2", "--size", "32",
                                          "--overwrite", "--no-video"])
    assert res.exit_code == 2 and (mine / "thesis.tex").exists()
