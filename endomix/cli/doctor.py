"""`endomix doctor`: what this machine can run, on one screen, with what to do about each gap."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Annotated, Any

import typer

from endomix.cli.common import JsonOut, Quiet, Verbose, emit_json, run, table


def _version(name: str) -> str | None:
    try:
        mod = __import__(name)
    except Exception:  # noqa: BLE001 - a broken install counts as missing
        return None
    return str(getattr(mod, "__version__", "?"))


def matcher_checks(weights: str | None, cuda: bool) -> list[dict[str, Any]]:
    """One row per seed matcher's weights (endomix.weights), then whether the default matcher can run."""
    from endomix.features.config import MatchingConfig
    from endomix.features.matchers import choose_matcher
    from endomix.features.usable import unusable
    from endomix.weights import WEIGHT_FILES, describe

    rows: list[dict[str, Any]] = [{"check": "sift", "ok": True, "value": "built in (OpenCV)", "advice": ""}]
    found = {"sift": True}
    for name in WEIGHT_FILES:
        d = describe(name, weights, check=unusable)
        found[name] = bool(d["ok"])
        advice = str(d["advice"]) + ("; --matcher sift works offline" if not d["ok"] else "")
        rows.append({"check": f"{name} weights", "ok": d["ok"], "value": d["where"], "advice": advice if not d["ok"]
                     else ""})
    rows.append({"check": "endomatcher weights", "ok": True, "value": "a checkpoint from `endomix train`, passed "
                 "with --weights", "advice": ""})
    default = MatchingConfig()  # build-sfm's default [build_sfm.matching]
    chosen, reason = choose_matcher(default, "cuda" if cuda else "cpu")
    needs = chosen.matcher.split("+")[-1]  # a sift+<learned> hybrid needs the learned weights
    ok = found.get(needs, False)
    rows.append({"check": "default matcher", "ok": ok, "value": f"{default.matcher} -> {reason}",
                 "advice": "" if ok else f"its weights are missing: {describe(needs, weights)['advice']}, "
                 "or use --matcher sift"})
    return rows


def gpu_stages(cuda: bool) -> dict[str, Any]:
    """Which build-sfm stages run on the GPU by default (``device = "auto"``) on this machine."""
    gpu = ["learned seed matching (DISK / ALIKED + LightGlue, LoFTR)", "track refinement and completion alignment",
           "training and dense matching"]
    return {"check": "stages on the GPU", "ok": True,
            "value": "; ".join(gpu) if cuda else "none (every stage on the CPU)",
            "advice": "" if cuda else "with CUDA, seed matching, track alignment and training move to the GPU"}


def checks(weights: str | None = None) -> list[dict[str, Any]]:
    """One row per check: name, ok, value, advice (empty when ok)."""
    rows: list[dict[str, Any]] = []
    tv = _version("torch")
    rows.append({"check": "torch", "ok": tv is not None, "value": tv or "missing",
                 "advice": "" if tv else "install the project: make test (or pip install -e .)"})
    if tv:
        import torch

        cuda = torch.cuda.is_available()
        dev = torch.cuda.get_device_name(0) if cuda else "none"
        rows.append({"check": "cuda", "ok": cuda, "value": dev,
                     "advice": "" if cuda else ("no GPU: training and LoFTR run on the CPU (slow); "
                                                "--matcher sift is CPU-friendly")})
    for name, advice in (("pycolmap", "pip install 'pycolmap>=4.2,<5' (needed by build-sfm)"),
                         ("kornia", "pip install 'kornia>=0.8,<0.10' (LoFTR seed matches)"),
                         ("cv2", "pip install opencv-python-headless"),
                         ("ray", "optional: pip install 'endomix[ray]' for --executor ray")):
        v = _version(name)
        rows.append({"check": name if name != "cv2" else "opencv", "ok": v is not None,
                     "value": v or "missing", "advice": "" if v else advice})
    cuda = rows[1]["ok"] if len(rows) > 1 and rows[1]["check"] == "cuda" else False
    rows += matcher_checks(weights, cuda)
    rows.append(gpu_stages(cuda))
    free = shutil.disk_usage(Path.cwd()).free / 2**30
    rows.append({"check": "free disk (cwd)", "ok": free > 5, "value": f"{free:.1f} GiB",
                 "advice": "" if free > 5 else "under 5 GiB free: datasets of many clips need tens of GiB"})
    rows.append({"check": "cpus", "ok": True, "value": str(os.cpu_count()), "advice": ""})
    return rows


def register(app: typer.Typer) -> None:
    @app.command("doctor")
    def doctor(
        weights: Annotated[str | None, typer.Option(
            "--weights", help="Look for matcher weights (LoFTR, DISK, ALIKED, LightGlue) here: a file or a "
                              "folder, as build-sfm --weights.")] = None,
        json_out: JsonOut = False,
        verbose: Verbose = False,
        quiet: Quiet = False,
    ) -> None:
        """Report versions, GPU, every matcher's weights, Ray and free disk, with what to do about each gap.

        Exits non-zero when something required is missing, the default matcher's weights included.

        Example: endomix doctor --json
        """

        def body() -> None:
            rows = checks(weights)
            optional = ("cuda", "ray")
            needed = [r["ok"] for r in rows if r["check"] not in optional and not r["check"].endswith(" weights")]
            if json_out:
                emit_json({"ok": all(needed), "checks": rows})
            else:
                typer.echo(table([{**r, "ok": "yes" if r["ok"] else "NO"} for r in rows],
                                 ["check", "ok", "value", "advice"]))
            if not all(needed):
                raise typer.Exit(1)

        run(body, verbose, quiet)
