"""`endomix build-mix`: every source of a mix file (``pipelines/endomix6.toml``) built with its recipe.

A mix file has a ``[mix]`` table (``name``; ``clip_seconds``, ``fps``, ``size`` for the clipping of
video sources; ``max_gap`` for the SfM and depth builds) and one ``[[sources]]`` table per domain:

- ``domain``: the dataset's name and folder (``OUT/<domain>``);
- ``kind``: ``depth`` (``build_depth``), ``sfm`` (``make_clips`` into ``OUT/clips/<domain>``, then
  ``build_sfm``; inputs that are clips already are not clipped again) or ``synthetic``
  (``build_synthetic``);
- ``recipe``: a TOML recipe (relative to the mix file), read for its ``[build_depth]``, ``[clip]``
  and ``[build_sfm]`` or ``[build_synthetic]`` table;
- ``input``: a path or a list of paths, relative to ``root`` (the current directory by default).
  For ``synthetic``, ``"clips"`` means the clips of this mix's SfM sources (``OUT/clips/*``);
- ``from_model = true`` (``sfm`` only): the input is an SfM model to import (COLMAP or Liu et al.'s
  layout), labelled without matching or mapping (``build-sfm --from-model``);
- ``options``, ``clip``: tables of stage settings overriding the recipe's (after ``[mix]``).

Sources are built one after the other by the function APIs (never subprocesses), the synthetic
sources that read ``"clips"`` last. Each build resumes on its own; a finished dataset folder that
verifies (and recorded no failed inputs) is skipped. A source whose input is missing, or whose build
fails, is recorded with its reason and the others go on. With ``executor.kind == "ray"`` Ray is
started (or joined at ``ray_address``) once and every build's work units run on it: the output
folder must be shared by all machines. ``OUT/mix.json`` is rewritten after each source (written to a
temporary name and renamed), and at the end holds Table I (``stats``) and every dataset's
``verify``.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from endomix.errors import EndomixError, InputError, MissingDependencyError
from endomix.executors import ExecutorConfig

log = logging.getLogger(__name__)

KINDS = ("depth", "sfm", "synthetic")
REPORT_NAME = "mix.json"
CLIPS_DIR = "clips"
MIX_KEYS = {"name", "max_gap", "clip_seconds", "fps", "size"}
SOURCE_KEYS = {"domain", "kind", "recipe", "input", "stage", "from_model", "options", "clip"}


@dataclass(frozen=True)
class MixSource:
    """One ``[[sources]]`` entry, its paths resolved."""

    domain: str
    kind: str
    recipe: Path | None
    inputs: tuple[str, ...]  # resolved paths, or "clips" for a synthetic source of this mix's clips
    stage: str = ""
    from_model: bool = False
    options: dict[str, Any] = field(default_factory=dict)
    clip: dict[str, Any] = field(default_factory=dict)

    @property
    def uses_mix_clips(self) -> bool:
        return self.kind == "synthetic" and self.inputs == ("clips",)


@dataclass(frozen=True)
class Mix:
    """A parsed mix file."""

    name: str
    path: Path
    settings: dict[str, Any]
    sources: tuple[MixSource, ...]


def load_mix(path: str | Path, root: str | Path | None = None) -> Mix:
    """Parse and check a mix file; ``root`` is where relative inputs are (default: the current folder)."""
    from endomix.config import read_toml

    path = Path(path)
    if not path.is_file():
        raise InputError(f"mix file {path} not found; pass a TOML file like pipelines/endomix6.toml")
    raw = read_toml(path)
    mix = dict(raw.get("mix", {}))
    unknown = sorted(set(mix) - MIX_KEYS)
    if unknown:
        raise InputError(f"{path}: unknown key '{unknown[0]}' in [mix]; valid keys: {', '.join(sorted(MIX_KEYS))}")
    entries = raw.get("sources")
    if not isinstance(entries, list) or not entries:
        raise InputError(f"{path} lists no [[sources]]; add one table per domain (domain, kind, recipe, input)")
    base = Path(root) if root is not None else Path.cwd()
    sources, seen = [], set()
    for i, e in enumerate(entries):
        where = f"{path}: source {i + 1}"
        unknown = sorted(set(e) - SOURCE_KEYS)
        if unknown:
            raise InputError(f"{where}: unknown key '{unknown[0]}'; valid keys: {', '.join(sorted(SOURCE_KEYS))}")
        domain, kind = str(e.get("domain", "")), str(e.get("kind", ""))
        if not domain or "/" in domain or domain in (CLIPS_DIR, ".", ".."):
            raise InputError(f"{where}: needs a domain name (a folder name, not {CLIPS_DIR!r})")
        if domain in seen:
            raise InputError(f"{where}: domain {domain!r} appears twice; give each source its own domain")
        seen.add(domain)
        if kind not in KINDS:
            raise InputError(f"{where} ({domain}): kind must be one of {', '.join(KINDS)}, got {kind!r}")
        recipe = None
        if e.get("recipe"):
            recipe = (path.parent / str(e["recipe"])).resolve()
            if not recipe.is_file():
                raise InputError(f"{where} ({domain}): recipe {recipe} not found")
        raw_in = e.get("input")
        if raw_in is None or raw_in == [] or raw_in == "":
            raise InputError(f"{where} ({domain}): needs an input (a path or a list of paths)")
        items = [raw_in] if isinstance(raw_in, str) else list(raw_in)
        if kind == "synthetic" and items == ["clips"]:
            inputs: tuple[str, ...] = ("clips",)
        else:
            inputs = tuple(str(p if (p := Path(str(x)).expanduser()).is_absolute() else (base / p)) for x in items)
        from_model = bool(e.get("from_model", False))
        if from_model and kind != "sfm":
            raise InputError(f"{where} ({domain}): from_model is for kind = \"sfm\"")
        sources.append(MixSource(domain, kind, recipe, inputs, str(e.get("stage", "")), from_model,
                                 dict(e.get("options", {})), dict(e.get("clip", {}))))
    # the synthetic sources of the mix's clips need the SfM sources' clips: they go last
    order = [s for s in sources if not s.uses_mix_clips] + [s for s in sources if s.uses_mix_clips]
    return Mix(str(mix.get("name", path.stem)), path.resolve(), mix, tuple(order))


# ----------------------------------------------------------------------------- one source


def _section(recipe: Path | None, name: str) -> dict[str, Any]:
    from endomix.config import read_toml

    return dict(read_toml(recipe).get(name, {})) if recipe is not None else {}


def _config(cls, recipe: Path | None, section: str, *layers: dict[str, Any]):
    """A stage config: the recipe's table, then each layer of overrides (None values skipped; dotted
    keys and nested tables merge into the recipe's nested tables)."""
    from endomix.config import from_dict, merge

    data = _section(recipe, section)
    for layer in layers:
        data = merge(data, layer)
    return from_dict(cls, data, prefix=f"[{section}].", section=section)


def _missing_inputs(src: MixSource) -> list[str]:
    return [p for p in src.inputs if p != "clips" and not Path(p).exists()]


def _is_clips(p: Path) -> bool:
    return (p / "clip.json").is_file() or (p / "clips.json").is_file()


def _depth_sequences(inputs: tuple[str, ...], cfg) -> list[Path]:
    """Each input that a reader opens is a sequence; any other folder is a folder of sequences."""
    from endomix.labels.depth import plan_units

    out: list[Path] = []
    for p in map(Path, inputs):
        if p.is_dir() and not plan_units([p], cfg, failures=[]):
            subs = sorted(c for c in p.iterdir() if c.is_dir() and not c.name.startswith("."))
            out.extend(subs or [p])
        else:
            out.append(p)
    return out


def _ex_fields(ex: ExecutorConfig) -> dict[str, Any]:
    return {"executor": ex.kind, "workers": ex.workers}


def _build_depth(src: MixSource, mix: Mix, out: Path, ex: ExecutorConfig) -> dict[str, Any]:
    from endomix.labels.depth import DepthLabelConfig, build_depth

    cfg = _config(DepthLabelConfig, src.recipe, "build_depth", {"domain": src.domain, "max_gap": mix.settings.get(
        "max_gap")}, src.options, _ex_fields(ex))
    return build_depth(_depth_sequences(src.inputs, cfg), out / src.domain, cfg)


def _clip_inputs(src: MixSource, mix: Mix, out: Path) -> list[str]:
    """Clip folders or clips roots for an SfM source: inputs that are clips already, the others clipped
    into ``OUT/clips/<domain>`` (resumable) with the recipe's ``[clip]`` table and the mix's settings."""
    from endomix.ingest.clips import ClipConfig, make_clips

    ready = [p for p in src.inputs if _is_clips(Path(p))]
    raw = [p for p in src.inputs if not _is_clips(Path(p))]
    if raw:
        mixed = {"seconds": mix.settings.get("clip_seconds"), "fps": mix.settings.get("fps"),
                 "size": mix.settings.get("size")}
        cfg = _config(ClipConfig, src.recipe, "clip", mixed, src.clip)
        rep = make_clips(raw, out / CLIPS_DIR / src.domain, cfg, command="endomix build-mix")
        for f in rep.failures:
            log.warning("%s: could not clip %s: %s", src.domain, f["input"], f["error"])
        if not rep.clips:
            first = rep.failures[0]["error"] if rep.failures else "no clips"
            raise InputError(f"no clips could be cut from the input(s) of {src.domain}: {first}")
        ready.append(str(out / CLIPS_DIR / src.domain))
    return ready


FROM_MODEL_KEYS = ("size", "model_format", "images")  # options of an imported model, not of SfmConfig


def _sfm_config(src: MixSource, mix: Mix):
    from endomix.labels.sfm.config import SfmConfig

    options = {k: v for k, v in src.options.items() if not (src.from_model and k in FROM_MODEL_KEYS)}
    return _config(SfmConfig, src.recipe, "build_sfm", {"domain": src.domain,
                                                         "labels.max_gap": mix.settings.get("max_gap")}, options)


def _build_sfm(src: MixSource, mix: Mix, out: Path, ex: ExecutorConfig) -> dict[str, Any]:
    from endomix.labels.sfm.build import build_sfm

    cfg = _sfm_config(src, mix)
    if src.from_model:
        return _build_from_model(src, mix, cfg, out / src.domain, ex)
    return build_sfm(_clip_inputs(src, mix, out), out / src.domain, cfg, ex)


def _build_from_model(src: MixSource, mix: Mix, cfg, dataset: Path, ex: ExecutorConfig) -> dict[str, Any]:
    """``build-sfm --from-model``: label existing reconstructions (COLMAP or ddl) as they are, resized to
    the source's ``options.size`` (else the mix's ``size``); track refinement and completion only when
    the source's options ask for them (they move the reference's observations), as on the command line."""
    try:
        from endomix.labels.sfm.from_model import build_from_models
    except ImportError:
        raise MissingDependencyError(
            f"{src.domain}: from_model needs the SfM model importer (endomix.labels.sfm.from_model, `build-sfm "
            "--from-model`), which this EndoMix does not have; merge branch `import` or reconstruct the source "
            "instead (drop from_model)") from None
    cfg = replace(cfg, refine_tracks=bool(src.options.get("refine_tracks", False)),
                  complete_tracks=bool(src.options.get("complete_tracks", False)))
    size = src.options.get("size", mix.settings.get("size"))
    return build_from_models(list(src.inputs), dataset, cfg, size, str(src.options.get("model_format", "auto")),
                             src.options.get("images"), ex)


def _build_synthetic(src: MixSource, mix: Mix, out: Path, ex: ExecutorConfig) -> dict[str, Any]:
    from endomix.labels.synthetic import SyntheticConfig, build_synthetic

    cfg = _config(SyntheticConfig, src.recipe, "build_synthetic", {"domain": src.domain}, src.options,
                  _ex_fields(ex))
    inputs: list[str | Path] = list(src.inputs)
    if src.uses_mix_clips:
        root = out / CLIPS_DIR
        inputs = sorted(p for p in root.iterdir() if (p / "clips.json").is_file()) if root.is_dir() else []
        if not inputs:
            raise InputError(f"{src.domain}: input \"clips\" means the clips of this mix's SfM sources, and none "
                             f"were cut (no {root}/*/clips.json); build an SfM source from videos first")
    return build_synthetic(inputs, out / src.domain, cfg)


BUILDERS = {"depth": _build_depth, "sfm": _build_sfm, "synthetic": _build_synthetic}


def finished(dataset: Path) -> bool:
    """A dataset folder that needs no build: a manifest, no failed inputs recorded, and it verifies."""
    from endomix.shards.format import MANIFEST_NAME
    from endomix.shards.verify import verify_dataset

    try:
        man = json.loads((dataset / MANIFEST_NAME).read_text())
    except (OSError, ValueError):
        return False
    return not man.get("input_failures") and not verify_dataset(dataset, deep=False)


def build_source(src: MixSource, mix: Mix, out: Path, ex: ExecutorConfig) -> dict[str, Any]:
    """Build (or skip, or fail) one source; returns its report entry (``status``: built, skipped or
    failed, with ``error``). Never raises for a user error: the mix goes on with the others."""
    entry: dict[str, Any] = {"domain": src.domain, "kind": src.kind, "stage": src.stage,
                             "recipe": str(src.recipe) if src.recipe else None, "inputs": list(src.inputs),
                             "dataset": str(out / src.domain), "status": "failed", "error": None}
    t0 = time.perf_counter()
    try:
        if (out / src.domain).is_dir() and finished(out / src.domain):
            log.info("%s: %s is finished and verifies; skipped", src.domain, out / src.domain)
            entry["status"] = "skipped"
        else:
            missing = _missing_inputs(src)
            if missing:
                raise InputError(f"source {src.domain}: input folder {missing[0]} does not exist; unpack the "
                                 f"dataset there or fix its input in {mix.path.name}")
            man = BUILDERS[src.kind](src, mix, out, ex)
            bad = man.get("input_failures") or []
            entry["status"] = "built"
            if bad:
                entry.update(status="failed", error=f"{len(bad)} input(s) failed; first: {bad[0]['input']}: "
                                                    f"{bad[0]['error']}")
    except EndomixError as exc:
        entry["error"] = str(exc)
    except Exception as exc:  # noqa: BLE001 - one source's crash must not stop the others
        log.debug("%s failed", src.domain, exc_info=True)
        entry["error"] = f"unexpected {type(exc).__name__}: {str(exc).strip().splitlines()[0] if str(exc) else ''}"
    entry["seconds"] = round(time.perf_counter() - t0, 1)
    if entry["status"] != "failed":
        try:
            from endomix.shards.reader import load_manifest

            entry["totals"] = load_manifest(out / src.domain)["totals"]
        except EndomixError as exc:
            entry.update(status="failed", error=str(exc))
    if entry["error"]:
        log.warning("%s: failed: %s", src.domain, entry["error"])
    return entry


# ----------------------------------------------------------------------------- the mix


def _write_report(out: Path, report: dict[str, Any]) -> None:
    from endomix.paths import atomic_write

    atomic_write(out / REPORT_NAME, json.dumps(report, indent=2, sort_keys=True, default=str),
                 out / (REPORT_NAME + ".tmp"))


def _start_ray(ex: ExecutorConfig) -> bool:
    """Start (or join) Ray once for the whole mix; True when this call started it."""
    try:
        import ray
    except ImportError:
        raise MissingDependencyError("--executor ray needs Ray: pip install 'endomix[ray]' (or use --executor "
                                     "local)") from None
    if ray.is_initialized():
        return False
    if ex.ray_address:
        ray.init(address=ex.ray_address, log_to_driver=False)
    else:
        ray.init(num_cpus=max(1, ex.workers), include_dashboard=False, log_to_driver=False)
    return True


def build_mix(mix_file: str | Path, out: str | Path, executor: ExecutorConfig | None = None,
              root: str | Path | None = None, only: list[str] | None = None) -> dict[str, Any]:
    """Build every source of ``mix_file`` into ``out/<domain>``; returns the report (``OUT/mix.json``).

    The report has ``sources`` (per source: ``status`` built / skipped / failed, ``error``,
    ``dataset``, ``totals``, ``seconds``), ``failed`` (the failed domains), ``stats`` (Table I of the
    built and skipped datasets, ``endomix stats``) and ``verify`` (per dataset, its problems).
    ``only`` limits the build to those domains.
    """
    from endomix.progress import progress, scope
    from endomix.report.stats import dataset_stats
    from endomix.shards.verify import verify_dataset

    mix = load_mix(mix_file, root)
    ex = executor or ExecutorConfig()
    sources = list(mix.sources)
    if only:
        unknown = sorted(set(only) - {s.domain for s in sources})
        if unknown:
            names = ", ".join(s.domain for s in sources)
            raise InputError(f"--only {unknown[0]}: no such domain in {mix.path.name} ({names})")
        sources = [s for s in sources if s.domain in only]
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} is an existing file, but a folder is written there; choose another path")
    out.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {"schema": "endomix.mix", "schema_version": 1, "name": mix.name,
                              "mix_file": str(mix.path), "settings": mix.settings, "sources": []}
    started = _start_ray(ex) if ex.kind == "ray" else False
    inner = replace(ex, pipeline=False) if ex.kind == "ray" else ex
    try:
        bar = progress(sources, desc=f"build-mix {mix.name}", total=len(sources), unit="domain")
        for i, src in enumerate(bar):
            if hasattr(bar, "set_postfix_str"):
                bar.set_postfix_str(f"{src.domain} ({src.kind})")
            log.info("build-mix [%d/%d] %s (%s)", i + 1, len(sources), src.domain, src.kind)
            with scope(src.domain):
                report["sources"].append(build_source(src, mix, out, inner))
            _write_report(out, report)
    finally:
        if started:
            import ray

            ray.shutdown()
    done = [Path(e["dataset"]) for e in report["sources"] if e["status"] in ("built", "skipped")]
    report["verify"] = {str(d): verify_dataset(d, deep=True) for d in done}
    for e in report["sources"]:
        probs = report["verify"].get(e["dataset"])
        if probs:
            e.update(status="failed", error=f"verify: {probs[0]}")
    good = [d for d in done if not report["verify"][str(d)]]
    report["stats"] = dataset_stats(good) if good else None
    report["failed"] = [e["domain"] for e in report["sources"] if e["status"] == "failed"]
    _write_report(out, report)
    return report
