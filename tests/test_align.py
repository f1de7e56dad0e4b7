"""The batched affine ECC (align.py) against OpenCV's ``findTransformECC`` (refine.align_patch), on
real cystoscopy frames and simulated frames, and its determinism."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from endomix.labels.sfm.align import AlignSettings, align_into_frame, align_many, frame_tensor
from endomix.labels.sfm.refine import RefineSettings, _prepare, align_patch, trusted, trusted_many


def _candidates(grey_a: np.ndarray, grey_b: np.ndarray, rng: np.random.Generator, n: int = 300):
    """Templates at corners of frame a, their optical-flow positions in b, started as refinement and
    completion are: about 0.5 px off, from a slightly wrong linear map."""
    pts = cv2.goodFeaturesToTrack(grey_a.astype(np.uint8), n, 0.01, 5).reshape(-1, 2).astype(np.float64)
    nxt, st, _ = cv2.calcOpticalFlowPyrLK(grey_a.astype(np.uint8), grey_b.astype(np.uint8),
                                          pts.astype(np.float32), None)
    ok = st[:, 0] == 1
    pts, nxt = pts[ok], nxt[ok].astype(np.float64)
    x0 = nxt + rng.normal(0, 0.5, nxt.shape)
    A = np.eye(2)[None] + rng.normal(0, 0.02, (len(pts), 2, 2))
    T = np.stack([cv2.getRectSubPix(grey_a, (17, 17), (float(p[0]), float(p[1]))) for p in pts])
    return T, A, x0


def _agreement(pairs, s: RefineSettings) -> tuple[float, np.ndarray, int]:
    """(share of candidates with the same accept/reject decision, |warp difference| of those both
    accept, number of candidates)."""
    rng = np.random.default_rng(0)
    same, n, diffs = 0, 0, []
    for ga, gb in pairs:
        mask = np.ones(gb.shape, np.uint8)
        T, A, x0 = _candidates(ga, gb, rng)
        xy, cc = align_into_frame(T, frame_tensor(gb, torch.device("cpu")), gb.shape, A, x0, AlignSettings(eps=s.eps))
        mine = trusted_many(xy, cc, x0, s, mask)
        for i in range(len(T)):
            r = align_patch(T[i], gb, A[i], x0[i], s)
            theirs = r is not None and trusted(r[0], r[1], x0[i], s, mask)
            same += int(theirs == mine[i])
            n += 1
            if theirs and mine[i]:
                diffs.append(float(np.hypot(*(r[0] - xy[i]))))
    return same / n, np.asarray(diffs), n


def _grey(rgb: np.ndarray) -> np.ndarray:
    return _prepare(rgb, RefineSettings())


# at OpenCV's usual stopping rule and at the build's (refine.ecc_eps): both aligners stop on the same rule
@pytest.mark.parametrize("eps", [1e-4, 1e-3])
def test_batched_aligner_agrees_with_opencv_on_real_frames(bladder_frames, eps):
    s = RefineSettings(eps=eps)
    frames = [_grey(cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)) for p in bladder_frames[:4]]
    same, d, n = _agreement(list(zip(frames[:-1], frames[1:], strict=True)), s)
    assert n > 600
    # The weakly textured bladder is the hard case (measured on these 3 pairs: 97.9% and 94.4%; on
    # all 10: 98.6% and 96.1%): OpenCV against itself with 0.001 grey levels of noise added agrees on
    # 99.2% of the decisions and 98.4% of the warps (docs/sfm.md, "Batched alignment"); the
    # differences are alignments whose Hessian is nearly singular.
    assert same >= 0.975, same
    assert np.mean(d < 0.01) >= 0.94, np.mean(d < 0.01)
    assert np.median(d) < 1e-3


@pytest.mark.parametrize("eps", [1e-4, 1e-3])
def test_batched_aligner_agrees_with_opencv_on_simulated_frames(sim24, eps):
    _, frames, _ = sim24
    s = RefineSettings(patch_px=11, eps=eps)
    grey = [_grey(f) for f in frames]
    pairs = [(grey[i], grey[i + 2]) for i in range(0, 20, 4)]
    same, d, n = _agreement(pairs, s)
    assert n > 300
    assert same >= 0.995, same
    assert np.mean(d < 0.01) >= 0.975, np.mean(d < 0.01)
    assert np.median(d) < 1e-4


def test_batched_aligner_recovers_a_known_warp_and_refuses_what_opencv_refuses():
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (96, 96)).astype(np.float32), (0, 0), 2.0)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)
    c, sn = np.cos(np.radians(10)), np.sin(np.radians(10))
    A = 1.3 * np.array([[c, -sn], [sn, c]]) @ np.array([[1.0, 0.1], [0.0, 1.0]])
    x_ref, x_true = np.array([47.3, 45.8]), np.array([50.6, 44.1])
    M = np.concatenate([A, (x_true - A @ x_ref)[:, None]], axis=1)
    other = (0.6 * cv2.warpAffine(img, M, img.shape[::-1], flags=cv2.INTER_CUBIC) + 20.0).astype(np.float32)
    tpl = cv2.getRectSubPix(img, (17, 17), (float(x_ref[0]), float(x_ref[1])))
    # second candidate: its search window leaves the frame, which OpenCV's crop refuses too
    T = np.stack([tpl, tpl])
    A0 = np.stack([A * 0.95, np.eye(2)])
    x0 = np.array([x_true + [0.9, -0.8], [5.0, 5.0]])
    xy, cc = align_into_frame(T, frame_tensor(other, torch.device("cpu")), other.shape, A0, x0, AlignSettings())
    assert cc[0] > 0.99 and np.hypot(*(xy[0] - x_true)) < 0.05, (xy[0] - x_true, cc[0])
    assert np.isnan(cc[1]) and align_patch(tpl, other, np.eye(2), x0[1], RefineSettings()) is None


def test_batched_aligner_gives_the_same_bytes_with_any_thread_count(bladder_frames):
    rng = np.random.default_rng(1)
    grey = [_grey(cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)) for p in bladder_frames[:3]]
    T, A, x0 = _candidates(grey[0], grey[1], rng)
    T2, A2, x02 = _candidates(grey[0], grey[2], rng)
    T, A, x0 = np.concatenate([T, T2]), np.concatenate([A, A2]), np.concatenate([x0, x02])
    frame_of = np.r_[np.full(len(T) - len(T2), 1), np.full(len(T2), 2)]
    images = {1: grey[1], 2: grey[2]}
    s = AlignSettings(chunk=64)   # several chunks per frame
    one = align_many(T, np.arange(len(T)), frame_of, A, x0, images, s, "cpu", threads=1)
    two = align_many(T, np.arange(len(T)), frame_of, A, x0, images, s, "cpu", threads=2)
    assert one[0].tobytes() == two[0].tobytes() and one[1].tobytes() == two[1].tobytes()
    # the chunk size only bounds memory: BLAS may round another batch shape differently, so results
    # agree to float precision except for the odd alignment that this tips over (same inputs and
    # chunk size always give the same bytes, above)
    big = align_many(T, np.arange(len(T)), frame_of, A, x0, images, AlignSettings(chunk=4096), "cpu")
    same_fail = np.isnan(big[1]) == np.isnan(one[1])
    assert np.mean(same_fail) >= 0.99
    ok = same_fail & ~np.isnan(one[1])
    assert np.mean(np.hypot(*(big[0][ok] - one[0][ok]).T) < 1e-3) >= 0.97


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_cuda_alignment_agrees_with_cpu(bladder_frames):
    rng = np.random.default_rng(2)
    grey = [_grey(cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)) for p in bladder_frames[:2]]
    T, A, x0 = _candidates(grey[0], grey[1], rng)
    fo = np.ones(len(T), np.int64)
    cpu = align_many(T, np.arange(len(T)), fo, A, x0, {1: grey[1]}, AlignSettings(), "cpu")
    gpu = align_many(T, np.arange(len(T)), fo, A, x0, {1: grey[1]}, AlignSettings(), "cuda")
    s = RefineSettings()
    mask = np.ones(grey[1].shape, np.uint8)
    a, b = trusted_many(*cpu, x0, s, mask), trusted_many(*gpu, x0, s, mask)
    # CUDA's float32 reductions sum in another order: the stated tolerance is the OpenCV one above
    assert np.mean(a == b) >= 0.98
    both = a & b
    assert np.mean(np.hypot(*(cpu[0][both] - gpu[0][both]).T) < 0.01) >= 0.95


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal of cuda where torch sees no GPU")
def test_align_many_takes_the_toolkit_device_rule():
    """``device`` goes through endomix.features.device.resolve_device: None and auto run (on the CPU
    here), cuda without a GPU is the one-line user error."""
    from endomix.errors import InputError

    empty = (np.zeros((0, 17, 17), np.float32), np.zeros(0, np.int64), np.zeros(0, np.int64),
             np.zeros((0, 2, 2)), np.zeros((0, 2)), {}, AlignSettings())
    for device in (None, "auto", "cpu"):
        xy, cc = align_many(*empty, device=device)
        assert xy.shape == (0, 2) and cc.shape == (0,)
    with pytest.raises(InputError, match="torch sees no CUDA GPU"):
        align_many(*empty, device="cuda")
