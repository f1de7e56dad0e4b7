import numpy as np
import pytest

from endomix import geometry as g


def test_project_backproject_roundtrip():
    rng = np.random.default_rng(0)
    K = np.array([[200.0, 0, 95.5], [0, 210.0, 80.2], [0, 0, 1]])
    xy = rng.uniform(0, 190, (100, 2))
    z = rng.uniform(1, 10, 100)
    xy2, z2 = g.project(g.backproject(xy, z, K), K)
    np.testing.assert_allclose(xy2, xy, atol=1e-9)
    np.testing.assert_allclose(z2, z)


def test_relative_pose_maps_points_between_cameras():
    rng = np.random.default_rng(1)

    def rand_pose():
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = rng.normal(size=3)
        return T

    Ta, Tb = rand_pose(), rand_pose()
    Xw = rng.normal(size=(10, 3))
    Xa, Xb = g.transform(Ta, Xw), g.transform(Tb, Xw)
    np.testing.assert_allclose(g.transform(g.relative_pose(Ta, Tb), Xa), Xb, atol=1e-12)
    np.testing.assert_allclose(g.invert_pose(Ta) @ Ta, np.eye(4), atol=1e-12)


def test_resize_keeps_integer_pixel_centres():
    # Halving a 4-pixel row: old centres 0..3 cover [-0.5, 3.5]; new centres 0, 1 are at old 0.5, 2.5.
    out = g.scale_points(np.array([[0.5, 2.5], [2.5, 0.5]]), 0.5, 0.5)
    np.testing.assert_allclose(out, [[0.0, 1.0], [1.0, 0.0]])
    K = np.array([[100.0, 0, 1.5], [0, 100.0, 1.5], [0, 0, 1]])
    K2 = g.scale_intrinsics(K, 0.5, 0.5)
    X = np.array([[0.1, -0.2, 2.0]])
    p1, _ = g.project(X, K)
    p2, _ = g.project(X, K2)
    np.testing.assert_allclose(g.scale_points(p1, 0.5, 0.5), p2, atol=1e-12)


def test_bilinear_sample():
    img = np.arange(12, dtype=float).reshape(3, 4)
    v = g.bilinear_sample(img, np.array([[0.0, 0.0], [1.5, 0.5], [3.0, 2.0], [3.5, 0.0]]))
    np.testing.assert_allclose(v[:3], [0.0, 3.5, 11.0])
    assert np.isnan(v[3])
    # clamped: a point off the image takes the nearest border value; channels are sampled alike
    pts = np.array([[3.5, 0.0], [-1.0, 5.0], [1.5, 0.5], [np.nan, 1.0]])
    c = g.bilinear_sample(img, pts, outside="clamp")
    np.testing.assert_allclose(c[:3], [3.0, 8.0, 3.5])
    assert np.isnan(c[3])
    two = g.bilinear_sample(np.stack([img, -img], axis=-1), pts, outside="clamp")
    assert two.shape == (4, 2)
    np.testing.assert_allclose(two[:3], np.stack([c[:3], -c[:3]], axis=1))
    with pytest.raises(ValueError, match="outside"):
        g.bilinear_sample(img, pts, outside="wrap")


def test_mask_helpers_use_nearest_pixel_centre_and_border():
    m = np.zeros((5, 6), bool)
    m[1:4, 1:5] = True
    pts = np.array([[1.4, 1.4], [0.6, 1.0], [0.4, 1.0], [5.4, 2.0], [-0.6, 0.0], [np.nan, 2.0]])
    assert g.inside_mask(m, pts).tolist() == [True, True, False, False, False, False]
    full = np.ones((5, 6), bool)
    e = g.erode_mask(full, 1)
    assert not e[0].any() and not e[:, 0].any() and e[1:4, 1:5].all()
    assert g.erode_mask(m, 0).tolist() == m.tolist()


def test_ransac_inliers_finds_the_outliers_and_refuses_too_few():
    rng = np.random.default_rng(0)
    H = np.array([[1.1, 0.05, 4.0], [-0.03, 0.95, -2.0], [1e-4, 0.0, 1.0]])
    xy0 = rng.uniform(0, 300, (60, 2))
    xy1 = g.project_h(H, xy0)
    xy1[:10] += rng.uniform(30, 60, (10, 2))  # ten gross outliers
    want = np.r_[np.zeros(10, bool), np.ones(50, bool)]
    assert np.array_equal(g.ransac_inliers(xy0, xy1, "homography", 1.0), want)
    # the same with a pinned seed, and by the fundamental matrix (a homography is one of its cases)
    assert np.array_equal(g.ransac_inliers(xy0, xy1, "homography", 1.0, seed=3), want)
    assert g.ransac_inliers(xy0, xy1, "fundamental", 1.0, seed=3)[10:].all()
    assert not g.ransac_inliers(xy0[:7], xy1[:7], "fundamental").any()
    assert not g.ransac_inliers(xy0[:3], xy1[:3], "homography").any()


def test_rotation_conversions_keep_their_conventions():
    """Quaternions are (x, y, z, w) everywhere they are read or written (scipy's order; Unity and the
    ddl layout use it too): a quarter turn about z, and round trips matrix -> quaternion -> matrix."""
    from endomix.labels.readers.common import quat_xyzw_to_matrix
    from endomix.labels.sfm.ddl import quaternion_xyzw
    from endomix.simulate.trajectory import rotvec_to_matrix

    quarter_z = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    h = np.sqrt(0.5)
    np.testing.assert_allclose(quat_xyzw_to_matrix(np.array([[0.0, 0.0, h, h]]))[0], quarter_z, atol=1e-15)
    np.testing.assert_allclose(quat_xyzw_to_matrix(np.array([[0.0, 0.0, 3 * h, 3 * h]]))[0], quarter_z, atol=1e-15)
    np.testing.assert_allclose(rotvec_to_matrix(np.array([[0.0, 0.0, np.pi / 2]]))[0], quarter_z, atol=1e-15)
    np.testing.assert_allclose(quaternion_xyzw(quarter_z), [0.0, 0.0, h, h], atol=1e-15)
    rng = np.random.default_rng(0)
    R = rotvec_to_matrix(rng.normal(0, 1.5, (50, 3)))
    q = np.stack([quaternion_xyzw(r) for r in R])
    assert (q[:, 3] >= 0).all()
    np.testing.assert_allclose(quat_xyzw_to_matrix(q), R, atol=1e-12)
    np.testing.assert_allclose(quat_xyzw_to_matrix(-q), R, atol=1e-12)  # q and -q: the same rotation
    # a quaternion without a direction gives NaN (the readers' pose check then refuses the pose)
    assert np.isnan(quat_xyzw_to_matrix(np.zeros((1, 4)))).all()
