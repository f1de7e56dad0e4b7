"""Dataset statistics per domain: the paper's Table I (Seqs, Frames, Pairs) and label figures.

:func:`dataset_stats` reads only each clip's :class:`~endomix.shards.clips.ClipMeta` (attributes and
small arrays: pairs, correspondence offsets, frame ids, the number of frames) and its per-label quality:
no frame is decoded, so it is fast on any size of dataset. Domains with the same name in several datasets are merged.

Per domain: clips (the paper's "Seqs"), frames, pairs, correspondences per pair (mean, median,
min, max), the frame gap of each pair ``|frame_ids[t] - frame_ids[s]|`` (source frame numbers; for
``synthetic`` pairs, which are warps of one frame, there is no gap and it is reported as n/a),
label types, and size on disk. Bytes are attributed by frames: each shard's file size is split
between its domains in proportion to the frames each stores there (frames dominate a shard's size).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from endomix.errors import InputError
from endomix.shards.clips import clip_ids, read_clip_meta, read_corr_quality
from endomix.shards.format import OBSERVED_SOURCE, OBSERVED_TARGET, QUALITY_FIELDS
from endomix.shards.reader import check_checksums, open_shard

COLUMNS = ["domain", "label_types", "seqs", "frames", "pairs", "corr_mean", "corr_median", "corr_min",
           "gap_median", "gap_max", "size_mb"]


def _collect(datasets: list[str | Path]) -> dict[str, dict[str, Any]]:
    """Per-domain raw arrays: corr counts per pair, gaps per non-synthetic pair, counts, bytes."""
    doms: dict[str, dict[str, Any]] = {}
    for d in datasets:
        man = check_checksums(d)
        for s in man.get("shards", []):
            path = Path(d) / s["file"]
            frames_by_dom: dict[str, int] = {}
            with open_shard(path) as f:
                for name in clip_ids(f):
                    meta = read_clip_meta(f, name)
                    dom, lt = meta.domain, meta.label_type
                    e = doms.setdefault(dom, {"datasets": [], "label_types": set(), "clips": 0, "frames": 0,
                                              "corr": [], "gaps": [], "bytes": 0.0, "quality": []})
                    if str(d) not in e["datasets"]:
                        e["datasets"].append(str(d))
                    e["label_types"].add(lt)
                    n = meta.n_frames
                    e["clips"] += 1
                    e["frames"] += n
                    frames_by_dom[dom] = frames_by_dom.get(dom, 0) + n
                    e["corr"].append(meta.corr_per_pair)
                    q = read_corr_quality(f, name)
                    if q is not None:
                        e["quality"].append({k: q[k] for k in QUALITY_FIELDS})
                    if lt != "synthetic":
                        pairs, fid = meta.pairs, meta.frame_ids
                        nums = meta.provenance.get("source_frame_numbers")
                        if nums and len(nums) == len(fid):
                            fid = np.asarray(nums, np.int64)  # file-name numbers: gaps in the names count
                        if len(pairs):
                            e["gaps"].append(np.abs(fid[pairs[:, 1]] - fid[pairs[:, 0]]).astype(np.int64))
            total = sum(frames_by_dom.values())
            size = path.stat().st_size
            for dom, n in frames_by_dom.items():
                doms[dom]["bytes"] += size * n / total if total else 0.0
    for e in doms.values():
        e["corr"] = np.concatenate(e["corr"]) if e["corr"] else np.zeros(0, np.int64)
        e["gaps"] = np.concatenate(e["gaps"]) if e["gaps"] else np.zeros(0, np.int64)
    return doms


def _summary(e: dict[str, Any]) -> dict[str, Any]:
    c, g = e["corr"], e["gaps"]
    vals, counts = np.unique(g, return_counts=True)
    gap_hist = {int(k): int(v) for k, v in zip(vals, counts, strict=True)}
    return {
        "datasets": e["datasets"],
        "label_types": sorted(e["label_types"]),
        "clips": e["clips"],
        "frames": e["frames"],
        "pairs": int(len(c)),
        "correspondences": int(c.sum()),
        "corr_per_pair": {
            "mean": float(c.mean()) if len(c) else None,
            "median": float(np.median(c)) if len(c) else None,
            "min": int(c.min()) if len(c) else None,
            "max": int(c.max()) if len(c) else None,
        },
        "frame_gap": None if not len(g) else {
            "mean": float(g.mean()), "median": float(np.median(g)), "min": int(g.min()), "max": int(g.max()),
            "histogram": gap_hist,
        },
        "bytes": int(round(e["bytes"])),
        "label_quality": quality_summary(e["quality"]),
    }


def quality_summary(parts: list[dict[str, np.ndarray]]) -> dict[str, Any] | None:
    """Distribution of the per-label quality (SfM labels): 5th/50th/95th percentiles and shares.

    None when no clip of the domain stores ``corr_quality``.
    """
    if not parts:
        return None
    q = {k: np.concatenate([p[k] for p in parts]) for k in QUALITY_FIELDS}
    n = len(q["observed"])
    if n == 0:
        return {"labels": 0}
    out: dict[str, Any] = {"labels": int(n)}
    for k in ("track_length", "tri_angle_deg", "point_error_px"):
        v = q[k].astype(np.float64)
        out[k] = {"p5": float(np.percentile(v, 5)), "median": float(np.median(v)),
                  "p95": float(np.percentile(v, 95))}
    r = np.concatenate([q["residual_s_px"], q["residual_t_px"]]).astype(np.float64)
    r = r[np.isfinite(r)]
    out["residual_px"] = None if not len(r) else {"p5": float(np.percentile(r, 5)), "median": float(np.median(r)),
                                                 "p95": float(np.percentile(r, 95))}
    obs = q["observed"]
    out["observed_in_source"] = float(np.mean(obs & OBSERVED_SOURCE > 0))
    out["observed_in_target"] = float(np.mean(obs & OBSERVED_TARGET > 0))
    out["observed_in_both"] = float(np.mean(obs == OBSERVED_SOURCE | OBSERVED_TARGET))
    return out


QUALITY_COLUMNS = ["domain", "labels", "track_p5", "track_median", "tri_angle_p5", "tri_angle_median",
                   "point_err_median", "point_err_p95", "observed_source", "observed_target"]


def quality_rows(stats: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per domain that stores label quality, for a text table (empty if none does)."""
    rows = []
    for name, d in stats["domains"].items():
        q = d.get("label_quality")
        if not q or not q.get("labels"):
            continue
        rows.append({"domain": name, "labels": q["labels"],
                     "track_p5": round(q["track_length"]["p5"], 1),
                     "track_median": round(q["track_length"]["median"], 1),
                     "tri_angle_p5": round(q["tri_angle_deg"]["p5"], 2),
                     "tri_angle_median": round(q["tri_angle_deg"]["median"], 2),
                     "point_err_median": round(q["point_error_px"]["median"], 3),
                     "point_err_p95": round(q["point_error_px"]["p95"], 3),
                     "observed_source": round(q["observed_in_source"], 3),
                     "observed_target": round(q["observed_in_target"], 3)})
    return rows


def dataset_stats(datasets: list[str | Path] | str | Path) -> dict[str, Any]:
    """Statistics of one or more datasets: ``{"datasets", "domains": {name: {...}}, "total": {...}}``.

    Each domain entry has ``clips``, ``frames``, ``pairs``, ``correspondences``, ``corr_per_pair``
    (mean/median/min/max), ``frame_gap`` (None for synthetic-only domains; else mean/median/min/max
    and a ``histogram`` {gap: pairs}), ``label_types``, ``bytes`` and the ``datasets`` it came from.
    """
    if isinstance(datasets, (str, Path)):
        datasets = [datasets]
    if not datasets:
        raise InputError("no datasets given; pass one or more dataset folders")
    raw = _collect(list(datasets))
    domains = {name: _summary(raw[name]) for name in sorted(raw)}
    total = {k: int(sum(v[k] for v in domains.values())) for k in ("clips", "frames", "pairs",
                                                                   "correspondences", "bytes")}
    return {"datasets": [str(d) for d in datasets], "domains": domains, "total": total}


def stats_rows(stats: dict[str, Any]) -> list[dict[str, Any]]:
    """One table row per domain plus a total row, with the :data:`COLUMNS` keys."""
    rows = []
    for name, d in stats["domains"].items():
        c, g = d["corr_per_pair"], d["frame_gap"]
        rows.append({
            "domain": name, "label_types": ",".join(d["label_types"]), "seqs": d["clips"],
            "frames": d["frames"], "pairs": d["pairs"],
            "corr_mean": "-" if c["mean"] is None else round(c["mean"], 1),
            "corr_median": "-" if c["median"] is None else c["median"],
            "corr_min": "-" if c["min"] is None else c["min"],
            "gap_median": "n/a" if g is None else g["median"], "gap_max": "n/a" if g is None else g["max"],
            "size_mb": round(d["bytes"] / 1e6, 2),
        })
    t = stats["total"]
    rows.append({"domain": "total", "label_types": "", "seqs": t["clips"], "frames": t["frames"],
                 "pairs": t["pairs"],
                 "corr_mean": round(t["correspondences"] / t["pairs"], 1) if t["pairs"] else "-",
                 "corr_median": "", "corr_min": "", "gap_median": "", "gap_max": "",
                 "size_mb": round(t["bytes"] / 1e6, 2)})
    return rows


def integer_bins(values: np.ndarray, max_bins: int = 40) -> np.ndarray:
    """Bin edges for integer counts: every bin spans a whole number of integers, centred on them."""
    lo, hi = int(np.min(values)), int(np.max(values))
    width = max(1, int(np.ceil((hi - lo + 1) / max_bins)))
    return np.arange(lo, hi + width + 1, width) - 0.5


def count_histogram(values: np.ndarray, label: str, title: str):
    """A histogram figure of integer counts: integer bins and plain integer ticks (no '+2e3' offset)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator, ScalarFormatter

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    ax.hist(values, bins=integer_bins(values), color="#3a6ea5", edgecolor="white", linewidth=0.5)
    for axis in (ax.xaxis, ax.yaxis):
        axis.set_major_locator(MaxNLocator(integer=True, nbins=8))
        fmt = ScalarFormatter(useOffset=False)
        fmt.set_scientific(False)
        axis.set_major_formatter(fmt)
    ax.set_xlabel(label)
    ax.set_ylabel("pairs")
    ax.set_title(title)
    fig.tight_layout()
    return fig


def write_plots(datasets: list[str | Path], out_dir: str | Path) -> list[Path]:
    """PNG histograms per domain of correspondences per pair and (where defined) frame gap."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    raw = _collect(list(datasets))
    written = []
    for name in sorted(raw):
        e = raw[name]
        for key, label in (("corr", "correspondences per pair"), ("gaps", "frame gap |t - s|")):
            values = e[key]
            if not len(values):
                continue
            fig = count_histogram(values, label, f"{name}: {label} ({len(values)} pairs)")
            safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name)
            p = out / f"{safe}_{'corr_per_pair' if key == 'corr' else 'frame_gap'}.png"
            tmp = p.with_name(p.stem + ".tmp.png")
            fig.savefig(tmp, format="png")
            plt.close(fig)
            tmp.replace(p)
            written.append(p)
    return written


def stats_json(stats: dict[str, Any]) -> str:
    """The stats as a JSON string (gap histogram keys become strings)."""
    return json.dumps(stats, indent=2, sort_keys=True)
