"""Pictures of an audit: the error distribution, and label overlays for a visual check."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from endomix.errors import InputError
from endomix.imagefiles import imwrite
from endomix.report.audit.clips import iter_clips, pick_pairs
from endomix.report.audit.score import THRESHOLDS_PX


def write_plots(errors: np.ndarray, out_dir: str | Path, title: str = "label error") -> list[Path]:
    """Histogram and CDF of the label errors as one PNG (matplotlib, Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if len(errors) == 0:
        raise InputError("no label could be scored against the ground truth, so there is nothing to plot")
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    hi = max(5.0, float(np.percentile(errors, 99)))
    a.hist(np.clip(errors, 0, hi), bins=60, range=(0, hi), color="#3a7bd5")
    a.set_xlabel("error (px)")
    a.set_ylabel("labels")
    a.set_title(f"{title}: histogram (clipped at {hi:.1f} px)")
    e = np.sort(errors)
    b.plot(e, np.arange(1, len(e) + 1) / len(e), color="#d53a3a")
    for t in THRESHOLDS_PX:
        b.axvline(t, color="grey", lw=0.5, ls="--")
    b.set_xscale("symlog", linthresh=1.0)
    b.set_xlabel("error (px)")
    b.set_ylabel("share of labels")
    b.set_ylim(0, 1)
    b.set_title(f"CDF (median {np.median(errors):.2f} px, n={len(errors)})")
    fig.tight_layout()
    path = out / "error_distribution.png"
    tmp = out / ".error_distribution.tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return [path]


def _colours(n: int) -> np.ndarray:
    hsv = np.stack(
        [np.linspace(0, 170, max(n, 1), endpoint=False), np.full(max(n, 1), 255), np.full(max(n, 1), 255)],
        axis=1,
    ).astype(np.uint8)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0][:n]


def _write_png(path: Path, rgb: np.ndarray) -> None:
    tmp = path.with_name("." + path.name + ".tmp.png")
    if not imwrite(tmp, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise InputError(f"could not write {path}")
    tmp.replace(path)


_OVERLAY_MIN_WIDTH = 720  # small frames are enlarged so the title and legend stay readable
_INK, _PAPER = (235, 235, 235), (32, 32, 32)


def _titled(canvas: np.ndarray, lines: list[str], legend: bool) -> np.ndarray:
    """``canvas`` under a dark header with one text line each, and optionally the colour-order legend."""
    font, scale, step = cv2.FONT_HERSHEY_SIMPLEX, 0.45, 18
    w = canvas.shape[1]
    head = np.full((step * len(lines) + (26 if legend else 8), w, 3), _PAPER, np.uint8)
    for k, text in enumerate(lines):
        cv2.putText(head, text, (6, step * (k + 1)), font, scale, _INK, 1, cv2.LINE_AA)
    if legend:
        y = step * len(lines) + 8
        bar = _colours(160)
        for i, col in enumerate(bar):
            head[y:y + 10, 6 + i] = col
        cv2.putText(head, "label colour: top row of the source ... bottom row (a line out of order is suspect)",
                    (172, y + 9), font, 0.4, _INK, 1, cv2.LINE_AA)
    return np.concatenate([head, canvas], axis=0)


def _enlarged(img: np.ndarray, k: int) -> np.ndarray:
    return img if k == 1 else cv2.resize(img, None, fx=k, fy=k, interpolation=cv2.INTER_NEAREST)


def _scaled(xy: np.ndarray, k: int) -> np.ndarray:
    # Integer pixel centres: pixel x covers [x-0.5, x+0.5], so after a k-fold enlargement its centre is k*x + (k-1)/2.
    return xy * k + (k - 1) / 2.0


def write_overlays(
    dataset: str | Path, out_dir: str | Path, max_pairs: int = 8, max_lines: int = 150, seed: int = 0
) -> list[Path]:
    """Draw labels for a visual check (no ground truth needed).

    Per clip, ``max_pairs`` sampled pairs: frames s and t side by side with up to ``max_lines``
    correspondences as lines, coloured by index after sorting by source row (so a wrong label
    shows as a line whose colour is out of place). And per stored frame, every label point that falls
    in it (x_s where it is a pair's source, x_t where it is the target): the shard stores no 3D points,
    and these are where the reconstruction's points project, as far as the labels go.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    written = []
    for clip in iter_clips(dataset):
        for p in pick_pairs(len(clip.pairs), max_pairs, rng):
            s, t = (int(v) for v in clip.pairs[p])
            c = clip.corr_of(p)
            total = len(c)
            if len(c) > max_lines:
                c = c[np.sort(rng.choice(len(c), max_lines, replace=False))]
            c = c[np.lexsort((c[:, 0], c[:, 1]))]  # index runs top to bottom: crossings stand out
            k = max(1, int(np.ceil(_OVERLAY_MIN_WIDTH / (2 * clip.width))))
            a, b = _enlarged(clip.read_frame(s), k), _enlarged(clip.read_frame(t), k)
            canvas = np.concatenate([a, b], axis=1).copy()
            w = a.shape[1]
            for _k, (col, row) in enumerate(zip(_colours(len(c)), _scaled(c, k), strict=False)):
                colour = tuple(int(v) for v in col)
                p0 = (int(round(row[0])), int(round(row[1])))
                p1 = (int(round(row[2])) + w, int(round(row[3])))
                cv2.line(canvas, p0, p1, colour, 1, cv2.LINE_AA)
                cv2.circle(canvas, p0, 2, colour, -1, cv2.LINE_AA)
                cv2.circle(canvas, p1, 2, colour, -1, cv2.LINE_AA)
            path = (
                out
                / f"{clip.clip_id}_pair{int(p):05d}_f{int(clip.frame_ids[s])}-{int(clip.frame_ids[t])}.png"
            )
            shown = f"all {total}" if len(c) == total else f"{len(c)} of {total} (random subsample)"
            canvas = _titled(canvas, [
                f"{clip.clip_id} ({clip.domain}, {clip.label_type}) pair {int(p)}: "
                f"frame {int(clip.frame_ids[s])} (left) -> frame {int(clip.frame_ids[t])} (right)",
                f"{shown} labels drawn", ], legend=True)
            _write_png(path, canvas)
            written.append(path)
        pts: dict[int, list[np.ndarray]] = {}
        for p in range(len(clip.pairs)):
            s, t = (int(v) for v in clip.pairs[p])
            c = clip.corr_of(p)
            pts.setdefault(s, []).append(c[:, :2])
            pts.setdefault(t, []).append(c[:, 2:])
        for i in sorted(pts)[:max_pairs]:
            k = max(1, int(np.ceil(_OVERLAY_MIN_WIDTH / clip.width)))
            img = _enlarged(clip.read_frame(i), k).copy()
            xy = np.unique(np.rint(np.concatenate(pts[i])).astype(np.int64), axis=0)
            for x, y in np.rint(_scaled(xy, k)).astype(np.int64):
                cv2.circle(img, (int(x), int(y)), max(1, k // 2), (0, 255, 0), -1)
            path = out / f"{clip.clip_id}_frame{int(clip.frame_ids[i]):06d}_points.png"
            img = _titled(img, [f"{clip.clip_id} ({clip.domain}) frame {int(clip.frame_ids[i])}",
                                f"green: the {len(xy)} pixels holding a label point of any pair"], legend=False)
            _write_png(path, img)
            written.append(path)
    return written

