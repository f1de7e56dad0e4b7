"""Batched affine ECC: many patch alignments into one frame at once, on the CPU or a CUDA device.

Track refinement and completion align hundreds of thousands of small reference patches (17 px at
384 px) into other frames. ``cv2.findTransformECC`` does one alignment per call, and at that size
its per-call overhead dominates (about 0.6 ms a call). :func:`align_into_frame` runs the same
algorithm on every candidate of a frame together, as tensor operations in torch: the forward-additive
affine ECC of Evangelidis and Psarakis (2008) exactly as OpenCV implements it (zero-mean normalised
correlation, the illumination factor lambda, the same update, stopping rule and the correlation of
the last iteration returned with the warp after its update), so the acceptance rule of the callers
(``refine.trusted``) keeps its meaning. Two details of OpenCV are reproduced on purpose because they
move the final warp by more than 0.01 px: ``warpAffine`` samples at positions rounded to 1/32 px, and
the search window is the crop ``refine.align_patch`` cuts (template pixels mapped outside it are
masked out, and a candidate whose window leaves the frame is refused).

Differences from OpenCV, all below the agreement test's tolerance (tests/test_align.py): image
gradients are central differences of the whole frame instead of the crop (they differ only on the
crop's border row), bilinear sampling uses the whole frame instead of a zero-padded crop, and the 6x6
solves are in float64.

Every candidate's alignment depends on its own inputs only, candidates are processed in fixed chunks
in input order, and no reduction runs across candidates, so the result does not depend on the thread
count (tested).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class AlignSettings:
    """ECC settings shared by refinement and completion (see ``refine.RefineSettings``)."""

    iterations: int = 50
    eps: float = 1e-4           # stop when the correlation changes by less than this (OpenCV's criterion)
    max_shift_px: float = 3.0   # only sizes the search window, as in refine.align_patch
    chunk: int = 2048           # candidates per tensor batch: bounds memory (about 30 MB at 17 px)


def resolve_device(device: str | None) -> torch.device:
    """``"auto"``/None: CUDA when available, else the CPU; otherwise the named device."""
    if device in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def frame_tensor(gray: np.ndarray, device: torch.device) -> torch.Tensor:
    """(1,3,H,W) float32: the frame and its x and y central-difference gradients (OpenCV's ECC kernel
    (-0.5, 0, 0.5); zero on the outer rows and columns), sampled together by one ``grid_sample``."""
    g = np.asarray(gray, np.float32)
    gx = np.zeros_like(g)
    gy = np.zeros_like(g)
    gx[:, 1:-1] = 0.5 * (g[:, 2:] - g[:, :-2])
    gy[1:-1, :] = 0.5 * (g[2:, :] - g[:-2, :])
    return torch.from_numpy(np.stack([g, gx, gy])[None]).to(device)


def window_radius(A: np.ndarray, patch_px: int, max_shift_px: float) -> np.ndarray:
    """(N,) the half side of the search window ``refine.align_patch`` crops around each candidate."""
    c = (patch_px - 1) / 2.0
    return np.ceil(c * np.maximum(1.0, np.abs(A).sum(axis=2).max(axis=1)) + max_shift_px + 3).astype(np.int64)


def align_into_frame(templates: np.ndarray, frame: torch.Tensor, shape: tuple[int, int], A: np.ndarray,
                     x0: np.ndarray, s: AlignSettings) -> tuple[np.ndarray, np.ndarray]:
    """Align every template into one frame.

    ``templates`` (N,S,S) float32 patches (their centre pixel is the point), ``frame`` the frame's
    :func:`frame_tensor`, ``shape`` its (H, W), ``A`` (N,2,2) the initial linear maps and ``x0``
    (N,2) the initial positions of the template centres in the frame (pixels, integer centres).
    Returns ``xy`` (N,2) where each template's centre lands and ``cc`` (N,) the final correlation;
    both NaN where OpenCV's ECC would fail (window outside the frame, no convergence, a NaN).
    """
    N = len(templates)
    xy = np.full((N, 2), np.nan)
    cc = np.full(N, np.nan)
    if N == 0:
        return xy, cc
    for k in range(0, N, s.chunk):
        sl = slice(k, min(N, k + s.chunk))
        xy[sl], cc[sl] = _align_chunk(templates[sl], frame, shape, A[sl], x0[sl], s)
    return xy, cc


def _monomials(S: int, dev: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(P,6) [X^2, XY, Y^2, X, Y, 1] and (P,3) [X, Y, 1] of the template grid: the affine Jacobian
    [gx X, gy X, gx Y, gy Y, gx, gy] factors into gradient products times these, so the Hessian and
    the projections onto the Jacobian are two matrix products instead of (m, P, 6) tensors."""
    yy, xx = np.mgrid[0:S, 0:S].astype(np.float64)
    X, Y = xx.ravel(), yy.ravel()
    m6 = np.stack([X * X, X * Y, Y * Y, X, Y, np.ones_like(X)], axis=1)
    m3 = np.stack([X, Y, np.ones_like(X)], axis=1)
    return (torch.from_numpy(m6.astype(np.float32)).to(dev), torch.from_numpy(m3.astype(np.float32)).to(dev))


def _hessian(q: torch.Tensor) -> torch.Tensor:
    """(m,6,6) J^T J from ``q`` (m,3,6): the products gx^2, gx gy, gy^2 contracted with the monomials.
    Parameter order (OpenCV's): p = [a11, a21, a12, a22, tx, ty], Jacobian columns
    [gx X, gy X, gx Y, gy Y, gx, gy]."""
    xx, xy, yy = q[:, 0], q[:, 1], q[:, 2]          # each (m,6) over [X^2, XY, Y^2, X, Y, 1]
    # column k of J = g_k * w_k with g = (gx, gy, gx, gy, gx, gy) and w = (X, X, Y, Y, 1, 1)
    g = [0, 1, 0, 1, 0, 1]
    w = ["X", "X", "Y", "Y", "1", "1"]
    mono = {("X", "X"): 0, ("X", "Y"): 1, ("Y", "X"): 1, ("Y", "Y"): 2, ("X", "1"): 3, ("1", "X"): 3,
            ("Y", "1"): 4, ("1", "Y"): 4, ("1", "1"): 5}
    prod = {(0, 0): xx, (0, 1): xy, (1, 0): xy, (1, 1): yy}
    rows = []
    for i in range(6):
        rows.append(torch.stack([prod[(g[i], g[j])][:, mono[(w[i], w[j])]] for j in range(6)], dim=1))
    return torch.stack(rows, dim=1)


def _project(gx: torch.Tensor, gy: torch.Tensor, v: torch.Tensor, m3: torch.Tensor) -> torch.Tensor:
    """(m,6) J^T v for the affine Jacobian, from (gx v, gy v) contracted with [X, Y, 1]."""
    r = torch.matmul(torch.stack([gx * v, gy * v], dim=1), m3)   # (m,2,3): rows gx/gy, cols X/Y/1
    return torch.stack([r[:, 0, 0], r[:, 1, 0], r[:, 0, 1], r[:, 1, 1], r[:, 0, 2], r[:, 1, 2]], dim=1)


def _warp_positions(M: torch.Tensor, x: torch.Tensor, y: torch.Tensor,
                    last: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Where ``warpAffine`` (INTER_LINEAR, WARP_INVERSE_MAP) samples the crop for template pixels
    (x, y): (m,2,P), and OpenCV's mask: the nearest crop pixel lies inside ``[0, last]`` (m,P)."""
    px = M[:, 0, 0, None] * x + M[:, 0, 1, None] * y + M[:, 0, 2, None]
    py = M[:, 1, 0, None] * x + M[:, 1, 1, None] * y + M[:, 1, 2, None]
    pos = torch.stack([px, py], dim=1)
    near = torch.floor(pos + 0.5)
    return pos, ((near >= 0) & (near <= last)).all(dim=1)


def _align_chunk(templates: np.ndarray, frame: torch.Tensor, shape: tuple[int, int], A: np.ndarray,
                 x0: np.ndarray, s: AlignSettings) -> tuple[np.ndarray, np.ndarray]:
    dev = frame.device
    N, S = templates.shape[0], templates.shape[1]
    H, W = shape
    c = (S - 1) / 2.0
    r = window_radius(A, S, s.max_shift_px)
    xi = np.rint(x0[:, 0]).astype(np.int64)
    yi = np.rint(x0[:, 1]).astype(np.int64)
    inside = (xi - r >= 0) & (yi - r >= 0) & (xi + r < W) & (yi + r < H)
    # the warp in the coordinates of the crop refine.align_patch cuts (float32, as OpenCV holds it):
    # positions are rounded to warpAffine's 1/32 px grid there, then shifted by the crop's integer
    # corner, so both sample the same points
    off = np.stack([xi - r, yi - r], axis=1)
    t = x0 - off - np.einsum("nij,j->ni", A, np.array([c, c]))
    warp = np.concatenate([A, t[:, :, None]], axis=2).astype(np.float32)
    hi = (2 * r).astype(np.float64)      # the crop's last pixel, for OpenCV's mask
    P = S * S
    yy, xx = np.mgrid[0:S, 0:S]
    gx_i = torch.from_numpy(xx.ravel().astype(np.float64)).to(dev)
    gy_i = torch.from_numpy(yy.ravel().astype(np.float64)).to(dev)
    m6, m3 = _monomials(S, dev)
    tmpl_all = torch.from_numpy(np.ascontiguousarray(templates.reshape(N, P), dtype=np.float32)).to(dev)
    scale = torch.tensor([2.0 / (W - 1), 2.0 / (H - 1)], dtype=torch.float64, device=dev).view(1, 2, 1)

    M_t = torch.from_numpy(warp).to(dev)
    off_t = torch.from_numpy(off.astype(np.float64)).to(dev).unsqueeze(-1)
    hi_t = torch.from_numpy(hi).to(dev).view(-1, 1, 1)
    rho = torch.full((N,), -1.0, dtype=torch.float64, device=dev)
    last = torch.full((N,), -s.eps, dtype=torch.float64, device=dev)
    failed = torch.zeros(N, dtype=torch.bool, device=dev)
    act_t = torch.from_numpy(np.flatnonzero(inside)).to(dev)
    eye6 = torch.eye(6, dtype=torch.float64, device=dev)
    for _ in range(s.iterations):
        m = len(act_t)
        if m == 0:
            break
        M = M_t[act_t]                                              # (m,2,3) float32
        pos, mask = _warp_positions(M.double(), gx_i, gy_i, hi_t[act_t])
        g = ((pos + off_t[act_t]) * scale - 1.0).float().transpose(1, 2).reshape(1, m, P, 2)
        v = torch.nn.functional.grid_sample(frame, g, mode="bilinear", padding_mode="zeros",
                                            align_corners=True)[0]   # (3,m,P)
        mf = mask.to(torch.float32)
        iw, gxw, gyw = v[0], v[1] * mf, v[2] * mf
        tm = tmpl_all[act_t]
        cnt = mf.sum(1)
        safe = cnt.clamp(min=1)
        i_mean = (iw * mf).sum(1) / safe
        t_mean = (tm * mf).sum(1) / safe
        izm = (iw - i_mean[:, None]) * mf
        iz = torch.where(mask, izm, iw)                              # OpenCV subtracts on the mask only
        tz = (tm - t_mean[:, None]) * mf
        img_norm = torch.sqrt((izm * izm).sum(1).double())
        tmp_norm = torch.sqrt((tz * tz).sum(1).double())
        q = torch.matmul(torch.stack([gxw * gxw, gxw * gyw, gyw * gyw], dim=1), m6)   # (m,3,6)
        Hs = _hessian(q.double())
        ip = _project(gxw, gyw, iz, m3).double()
        tp = _project(gxw, gyw, tz, m3).double()
        corr = (tz * iz).sum(1).double()
        a = act_t
        last[a] = rho[a]
        rho_a = corr / (img_norm * tmp_norm)
        rho[a] = rho_a
        fin = torch.isfinite(Hs).all(dim=2).all(dim=1)
        Hinv, info = torch.linalg.inv_ex(torch.where(fin[:, None, None], Hs, eye6))
        ok_h = fin & (info == 0)
        iph = torch.bmm(Hinv, ip.unsqueeze(-1)).squeeze(-1)
        lam_n = img_norm ** 2 - (ip * iph).sum(1)
        lam_d = corr - (tp * iph).sum(1)
        bad = ~torch.isfinite(rho_a) | (lam_d <= 0) | ~ok_h
        lam = lam_n / torch.where(bad, torch.ones_like(lam_d), lam_d)
        err = lam.float()[:, None] * tz - iz
        ep = _project(gxw, gyw, err, m3).double()
        dp = torch.bmm(Hinv, ep.unsqueeze(-1)).squeeze(-1).float()
        upd = torch.stack([dp[:, 0], dp[:, 2], dp[:, 4], dp[:, 1], dp[:, 3], dp[:, 5]], dim=1).view(-1, 2, 3)
        good = ~bad
        M_t[a[good]] = M[good] + upd[good]
        failed[a[bad]] = True
        cont = good & ((rho_a - last[a]).abs() >= s.eps)
        act_t = a[cont]
    Mf = M_t.cpu().numpy().astype(np.float64)
    done = inside & ~failed.cpu().numpy()
    out_xy = np.full((N, 2), np.nan)
    out_cc = np.full(N, np.nan)
    out_xy[done] = Mf[done, :, :2] @ np.array([c, c]) + Mf[done, :, 2] + off[done]
    out_cc[done] = rho.cpu().numpy()[done]
    return out_xy, out_cc


def align_many(templates: np.ndarray, template_of: np.ndarray, frame_of: np.ndarray, A: np.ndarray, x0: np.ndarray,
               images: dict[int, np.ndarray], s: AlignSettings, device: str | None = "auto",
               threads: int = 1, desc: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`align_into_frame` for candidates into many frames: candidate ``k`` aligns template
    ``templates[template_of[k]]`` into ``images[frame_of[k]]`` (grey float32 frames; templates are
    shared by index so that a point's patch is held once). Frames are processed one at a time in sorted order
    and the result does not depend on ``threads`` (torch's intra-op threads for the call, restored
    afterwards). Returns ``xy`` (N,2) and ``cc`` (N,), NaN where an alignment failed."""
    from endomix.progress import progress

    dev = resolve_device(device)
    N = len(frame_of)
    xy = np.full((N, 2), np.nan)
    cc = np.full(N, np.nan)
    if N == 0:
        return xy, cc
    order = np.argsort(frame_of, kind="stable")
    fs, starts = np.unique(frame_of[order], return_index=True)
    bounds = np.append(starts, N)
    before = torch.get_num_threads()
    torch.set_num_threads(max(1, int(threads)))
    try:
        with torch.inference_mode():
            for j in progress(range(len(fs)), desc=desc, total=len(fs)) if desc else range(len(fs)):
                idx = order[bounds[j]:bounds[j + 1]]
                img = images[int(fs[j])]
                xy[idx], cc[idx] = align_into_frame(templates[template_of[idx]], frame_tensor(img, dev), img.shape,
                                                    A[idx], x0[idx], s)
    finally:
        torch.set_num_threads(before)
    return xy, cc
