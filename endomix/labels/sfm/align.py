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

from endomix.features.device import resolve_device


@dataclass(frozen=True)
class AlignSettings:
    """ECC settings shared by refinement and completion (see ``refine.RefineSettings``)."""

    iterations: int = 50
    eps: float = 1e-4           # stop when the correlation changes by less than this (OpenCV's criterion)
    max_shift_px: float = 3.0   # only sizes the search window, as in refine.align_patch
    chunk: int = 2048           # candidates per tensor batch: bounds memory (about 30 MB at 17 px)
    # Giving up early on alignments that cannot be trusted (their result is then NaN): moved farther
    # than max_shift_px + give_up_margin_px from the start, or, after give_up_after iterations,
    # correlating below give_up_ncc. OpenCV would run them to the iteration limit only for the
    # caller to refuse them; on the simulator they are most of the iterations (docs/sfm.md,
    # "Batched alignment"). None: never.
    give_up_margin_px: float | None = 2.0
    give_up_ncc: float | None = None
    give_up_after: int = 10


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


def _hessian_index() -> torch.Tensor:
    """(36,) where each entry of J^T J lies in the (6 monomials, 3 gradient products) result of
    :func:`_align_chunk` flattened to 18 rows (monomial-major): parameter order
    p = [a11, a21, a12, a22, tx, ty] (OpenCV's), Jacobian column k = g_k w_k with
    g = (gx, gy, gx, gy, gx, gy) and w = (X, X, Y, Y, 1, 1)."""
    g = [0, 1, 0, 1, 0, 1]
    w = ["X", "X", "Y", "Y", "1", "1"]
    mono = {("X", "X"): 0, ("X", "Y"): 1, ("Y", "X"): 1, ("Y", "Y"): 2, ("X", "1"): 3, ("1", "X"): 3,
            ("Y", "1"): 4, ("1", "Y"): 4, ("1", "1"): 5}
    prod = {(0, 0): 0, (0, 1): 1, (1, 0): 1, (1, 1): 2}   # rows: gx^2, gx gy, gy^2
    return torch.tensor([mono[(w[i], w[j])] * 3 + prod[(g[i], g[j])] for i in range(6) for j in range(6)])


def _align_chunk(templates: np.ndarray, frame: torch.Tensor, shape: tuple[int, int], A: np.ndarray,
                 x0: np.ndarray, s: AlignSettings) -> tuple[np.ndarray, np.ndarray]:
    dev = frame.device
    N, S = templates.shape[0], templates.shape[1]
    H, W = shape
    c = (S - 1) / 2.0
    P = S * S
    r = window_radius(A, S, s.max_shift_px)
    xi = np.rint(x0[:, 0]).astype(np.int64)
    yi = np.rint(x0[:, 1]).astype(np.int64)
    inside = (xi - r >= 0) & (yi - r >= 0) & (xi + r < W) & (yi + r < H)
    # the warp in the coordinates of the crop refine.align_patch cuts (float32, as OpenCV holds it);
    # sampling positions are shifted by the crop's integer corner and normalised for grid_sample
    off = np.stack([xi - r, yi - r], axis=1).astype(np.float64)
    t = x0 - off - np.einsum("nij,j->ni", A, np.array([c, c]))
    M_t = torch.from_numpy(np.concatenate([A, t[:, :, None]], axis=2).astype(np.float32)).to(dev)
    sc = np.array([2.0 / (W - 1), 2.0 / (H - 1)])
    norm_t = torch.from_numpy((off * sc - 1.0).astype(np.float32)).to(dev).unsqueeze(-1)    # (N,2,1)
    scale = torch.from_numpy(sc.astype(np.float32)).to(dev).view(1, 2, 1)
    last_px = torch.from_numpy((2 * r).astype(np.float32)).to(dev).view(-1, 1, 1)

    yy, xx = np.mgrid[0:S, 0:S]
    grid = torch.from_numpy(np.stack([xx.ravel(), yy.ravel(), np.ones(P)]).astype(np.float32)).to(dev)  # (3,P)
    corners = torch.tensor([[0.0, S - 1.0, 0.0, S - 1.0], [0.0, 0.0, S - 1.0, S - 1.0], [1.0, 1.0, 1.0, 1.0]],
                           dtype=torch.float32, device=dev)
    m6, m3 = _monomials(S, dev)
    m6t, m3t = m6.t().contiguous(), m3.t().contiguous()
    hidx = _hessian_index().to(dev)
    T = torch.from_numpy(np.ascontiguousarray(templates.reshape(N, P), dtype=np.float32)).to(dev)
    # the zero-mean template and its norm where every template pixel maps inside its crop (the mask
    # all ones): the masked form below computes exactly these then, bit for bit
    T_z = T - T.sum(1, keepdim=True) / torch.full((1, 1), float(P), device=dev)
    T_n = torch.sqrt((T_z.double() ** 2).sum(1))
    start = torch.from_numpy(x0 - off).to(dev)                     # the centres' start, crop coordinates
    cvec = torch.tensor([c, c, 1.0], dtype=torch.float32, device=dev)

    rho = torch.full((N,), -1.0, dtype=torch.float64, device=dev)
    last = torch.full((N,), -s.eps, dtype=torch.float64, device=dev)
    failed = torch.from_numpy(~inside).to(dev)
    act = torch.from_numpy(np.flatnonzero(inside)).to(dev)
    eye6 = torch.eye(6, dtype=torch.float64, device=dev)
    for it in range(s.iterations):
        m = len(act)
        if m == 0:
            break
        M = M_t[act]                                               # (m,2,3)
        # the sampling positions normalised for grid_sample: the warp scaled, then shifted by the
        # crop's corner; grid_sample reads the (m,P,2) view of the transposed product in place
        Mg = M * scale
        Mg[:, :, 2:] += norm_t[act]
        g = torch.matmul(Mg, grid).transpose(1, 2).unsqueeze(0)
        v = torch.nn.functional.grid_sample(frame, g, mode="bilinear", padding_mode="zeros",
                                            align_corners=True)[0]   # (3,m,P): image, gx, gy
        iw = v[0]
        # OpenCV masks template pixels whose nearest crop pixel lies outside its crop (weak texture
        # near a frame's dark border: without the mask 1.5% more decisions differ on the bladder).
        # A pixel is masked once it maps below -0.5 or beyond last + 0.5 (it rounds outside); an affine
        # map keeps every pixel inside its corners' hull, so with all four corners within 0.499 px of
        # the crop the mask is all ones and the unmasked arithmetic is the masked one.
        cp = torch.matmul(M, corners)                               # (m,2,4)
        lp = last_px[act]
        inner = ((cp.amin(dim=2) >= -0.499) & (cp.amax(dim=2) <= lp[:, :, 0] + 0.499)).all(dim=1)
        edge = torch.nonzero(~inner)[:, 0]
        iz = iw - iw.sum(1, keepdim=True) / torch.full((1, 1), float(P), device=dev)
        tz, tn = T_z[act], T_n[act]                                 # gathered: written in place below
        img_norm = torch.sqrt((iz.double() ** 2).sum(1))
        if len(edge):
            # the candidates near their crop's border get the masked form, row by row
            near = torch.floor(torch.matmul(M[edge], grid) + 0.5)   # crop pixels
            inside_px = ((near >= 0) & (near <= lp[edge])).all(dim=1)           # (e,P)
            mf = inside_px.float()
            cnt = mf.sum(1, keepdim=True).clamp(min=1)
            v[1:, edge] *= mf
            tm = T[act[edge]]
            tz_e = (tm - (tm * mf).sum(1, keepdim=True) / cnt) * mf
            iw_e = iw[edge]
            izm_e = (iw_e - (iw_e * mf).sum(1, keepdim=True) / cnt) * mf
            iz[edge] = torch.where(inside_px, izm_e, iw_e)          # OpenCV subtracts on the mask only
            tz[edge] = tz_e
            tn[edge] = torch.sqrt((tz_e.double() ** 2).sum(1))
            img_norm[edge] = torch.sqrt((izm_e.double() ** 2).sum(1))
        gx, gy = v[1], v[2]
        corr = (tz * iz).sum(1).double()
        # J^T J and J^T i, J^T t as products of gradient products with the grid's monomials, one
        # BLAS product each with the candidates along its long side (3x faster than (m,k,P) x (P,6))
        X = torch.empty((7, m, P), dtype=torch.float32, device=dev)
        for k, (a, b) in enumerate(((gx, gx), (gx, gy), (gy, gy), (gx, iz), (gy, iz), (gx, tz), (gy, tz))):
            torch.mul(a, b, out=X[k])
        H3 = torch.matmul(m6t, X[:3].view(3 * m, P).t())           # (6, 3m)
        Hs = H3.view(18, m)[hidx].t().reshape(m, 6, 6).double()
        pr = torch.matmul(m3t, X[3:].view(4 * m, P).t()).view(3, 2, 2, m)  # (monomial, i|t, gx|gy, cand)
        ip = pr[:, 0].reshape(6, m).t().double()                   # J^T i, p order
        tp = pr[:, 1].reshape(6, m).t().double()                   # J^T t
        last[act] = rho[act]
        rho_a = corr / (img_norm * tn)
        rho[act] = rho_a
        fin = torch.isfinite(Hs).flatten(1).all(dim=1)
        Hinv, info = torch.linalg.inv_ex(torch.where(fin[:, None, None], Hs, eye6))
        iph = torch.bmm(Hinv, ip.unsqueeze(-1)).squeeze(-1)
        lam_n = img_norm ** 2 - (ip * iph).sum(1)
        lam_d = corr - (tp * iph).sum(1)
        bad = ~fin | (info != 0) | ~torch.isfinite(rho_a) | (lam_d <= 0)
        lam = lam_n / torch.where(bad, torch.ones_like(lam_d), lam_d)
        # OpenCV's step: dp = H^-1 J^T (lambda t - i) = H^-1 (lambda J^T t - J^T i)
        dp = torch.bmm(Hinv, (lam[:, None] * tp - ip).unsqueeze(-1)).squeeze(-1).float()
        upd = dp[:, [0, 2, 4, 1, 3, 5]].view(-1, 2, 3)
        good = ~bad
        Mn = M + upd
        M_t[act[good]] = Mn[good]
        failed[act[bad]] = True
        cont = good & ((rho_a - last[act]).abs() >= s.eps)
        give_up = torch.zeros_like(cont)
        if s.give_up_margin_px is not None:
            centre = torch.matmul(Mn, cvec).double()
            give_up |= (centre - start[act]).norm(dim=1) > s.max_shift_px + s.give_up_margin_px
        if s.give_up_ncc is not None and it + 1 >= s.give_up_after:
            give_up |= rho_a < s.give_up_ncc
        give_up &= cont
        failed[act[give_up]] = True
        act = act[cont & ~give_up]
    Mf = M_t.cpu().numpy().astype(np.float64)
    done = ~failed.cpu().numpy()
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
    shared by index so that a point's patch is held once). Returns ``xy`` (N,2) and ``cc`` (N,), NaN
    where an alignment failed.

    On the CPU, ``threads`` frames are aligned at once, each in one torch thread: the tensors of one
    frame are small, and torch's own threads on them were 5x slower than one on a loaded 2-core
    machine (docs/sfm.md, "Batched alignment"). Each frame's result depends on that frame alone and
    lands in its own rows, so any thread count gives the same bytes.
    """
    from concurrent.futures import ThreadPoolExecutor

    from endomix.progress import progress

    dev = torch.device(resolve_device(device or "auto"))  # None: auto, as before
    N = len(frame_of)
    xy = np.full((N, 2), np.nan)
    cc = np.full(N, np.nan)
    if N == 0:
        return xy, cc
    order = np.argsort(frame_of, kind="stable")
    fs, starts = np.unique(frame_of[order], return_index=True)
    bounds = np.append(starts, N)

    def one(j: int) -> None:
        idx = order[bounds[j]:bounds[j + 1]]
        img = images[int(fs[j])]
        with torch.inference_mode():
            xy[idx], cc[idx] = align_into_frame(templates[template_of[idx]], frame_tensor(img, dev), img.shape,
                                                A[idx], x0[idx], s)

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        workers = 1 if dev.type == "cuda" else max(1, int(threads))
        with ThreadPoolExecutor(workers) as ex:
            jobs = ex.map(one, range(len(fs)))
            for _ in (progress(jobs, desc=desc, total=len(fs)) if desc else jobs):
                pass
    finally:
        torch.set_num_threads(before)
    return xy, cc
