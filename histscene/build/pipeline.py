"""Run the build stages of a scene in order, skipping the ones whose inputs have not changed.

Each stage is a module ``histscene.build.<stage>`` exposing
``run(*, scene: SceneConfig, layout: SceneLayout, overwrite: bool = False) -> dict``. STAGE_INPUTS declares
what each stage reads: config sections, earlier stages, and scene files no stage writes. A stage's
fingerprint is a digest of exactly those (an earlier stage's fingerprint standing for its outputs). When a
stage finishes, a marker ``stages/<stage>.done.json`` records its fingerprint, the digest of each input, its
wall time, peak memory and summary. A stage runs when its fingerprint differs from its marker's, when it has
no marker (never finished, or interrupted: each stage resumes its own per-item work where it can), or when
a stage whose outputs it reads runs (:func:`upstream`). :func:`plan` says which stages would run and why
without running any.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import json
import logging
import os
import resource
import sys
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from histscene.config import ConfigError, SceneConfig, dump_toml
from histscene.layout import SceneLayout, atomic_path, read_json, write_json

log = logging.getLogger("histscene.build")

# stage name -> module (a plain dict, in pipeline order)
STAGES: dict[str, str] = {
    "ingest": "histscene.build.ingest",
    "reconstruct": "histscene.build.reconstruct",
    "align": "histscene.build.align",
    "register": "histscene.build.register",
    "filter": "histscene.build.filter_targets",
    "neural": "histscene.build.neural",
    "validate": "histscene.build.validate",
    "split": "histscene.build.split",
    "audit": "histscene.build.audit",
}

# What each stage reads (a plain dict, one entry per stage of STAGES):
# - "config": the config sections (dotted attribute paths of SceneConfig, e.g. "build.register") or single
#   keys it reads; a path that names a sub-table not present yet also matches the flat keys that carry its
#   name as a prefix ("build.register.learned" = the table [build.register.learned], or the
#   build.register.learned_* keys of a config that keeps them flat);
# - "config_if" (optional): (path, values, paths): the config paths it reads only while the key at path has
#   one of those values;
# - "derived" (optional): keys of DERIVED, what the stage resolves from the config and the machine (the features
#   that ``auto`` resolves to against the installed weights);
# - "stages": the earlier stages whose outputs it reads (their fingerprints are part of its own);
# - "files": the scene-folder files it reads that no build stage writes (SceneLayout attribute names, hashed
#   by content), such as the review decisions that `histscene review` edits.
STAGE_INPUTS: dict[str, dict[str, tuple]] = {
    "ingest": {"config": ("origin", "area", "historic_before_year", "sources"), "stages": (), "files": ()},
    "reconstruct": {
        "config": ("origin", "build.reconstruct"),
        # learned matching of the contemporary frames uses the register stage's matcher settings (those of its
        # features and their verification, not the settings of registering a photo)
        "config_if": (
            (
                "build.reconstruct.features",
                ("auto", "aliked-lightglue"),
                (
                    "build.register.features",
                    "build.register.verify_max_error_px",
                    *(f"build.register.learned.{k}" for k in ("weights_dir", "device", "max_keypoints", "max_side")),
                ),
            ),
        ),
        "stages": ("ingest",),
        "files": (),
        "derived": ("features",),
    },
    "align": {"config": ("origin", "build.align"), "stages": ("ingest", "reconstruct"), "files": ()},
    "register": {
        "config": ("build.register",),
        "stages": ("ingest", "reconstruct", "align"),
        "files": (),
        "derived": ("features",),
    },
    "filter": {"config": ("build.filter",), "stages": ("ingest",), "files": ()},
    "neural": {"config": ("build.neural",), "stages": ("ingest", "reconstruct", "align"), "files": ()},
    "validate": {"config": ("build.validate",), "stages": ("ingest", "align", "register"), "files": ()},
    "split": {
        "config": ("name", "title"),
        "stages": ("ingest", "align", "register", "filter", "validate"),
        "files": ("decisions",),
    },
    "audit": {
        "config": ("name",),
        "stages": ("ingest", "reconstruct", "align", "register", "filter", "split"),
        "files": (),
    },
}


def _features(scene: SceneConfig) -> dict:
    from histscene.build.learned.choice import scene_choice

    return scene_choice(scene).fingerprint()


# what stages resolve from the config and the machine, by the names STAGE_INPUTS' "derived" uses
DERIVED = {"features": _features}


@dataclass(kw_only=True)
class StageResult:
    stage: str
    skipped: bool  # True when a valid marker existed and the stage did not run
    seconds: float  # wall time of this run (0 when skipped)
    peak_rss_mb: float  # peak resident memory of the process after the stage, MiB
    summary: dict = field(default_factory=dict)


@dataclass(kw_only=True)
class StagePlan:
    stage: str
    run: bool  # True when the build would run this stage
    reasons: list[str]  # why it runs (empty when it is skipped)
    fingerprint: str  # the stage's current fingerprint (16 hex digits)
    finished_at: str | None = None  # when its marker was written (None: never finished)


_MISSING = "<absent>"


def _config_value(data: dict, path: str):
    """The JSON-able value at a dotted path of ``SceneConfig.to_dict()`` (``_MISSING`` when there is none)."""
    *parents, last = path.split(".")
    for p in parents:
        if not isinstance(data, dict) or p not in data:
            return _MISSING
        data = data[p]
    if not isinstance(data, dict):
        return _MISSING
    if last in data:
        return data[last]
    flat = {k: v for k, v in data.items() if k.startswith(f"{last}_")}  # a sub-table kept as prefixed keys
    return flat or _MISSING


def _digest(value) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _file_digest(path: Path) -> str:
    if not path.is_file():
        return _MISSING
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def _config_paths(data: dict, decl: dict) -> tuple[str, ...]:
    """The config paths a stage reads with this config: its "config" and the "config_if" paths whose
    condition holds."""
    extra = [paths for cond, values, paths in decl.get("config_if", ()) if _config_value(data, cond) in values]
    return tuple(decl["config"]) + tuple(p for paths in extra for p in paths)


def all_inputs(scene: SceneConfig, layout: SceneLayout) -> dict[str, dict[str, dict[str, str]]]:
    """Per stage, the digests of everything it reads: {"config": {path: digest}, "files": {name: digest},
    "stages": {earlier stage: its fingerprint}} (an earlier stage's fingerprint covers its own inputs)."""
    data = scene.to_dict()
    derived: dict[str, str] = {}  # computed once, for the stages that declare them
    out: dict[str, dict[str, dict[str, str]]] = {}
    for stage, decl in STAGE_INPUTS.items():  # pipeline order: an earlier stage's entry is already there
        config = {p: _digest(_config_value(data, p)) for p in _config_paths(data, decl)}
        out[stage] = {
            "config": _as_marked(_marker_config(layout, stage), data, config),
            "files": {name: _file_digest(getattr(layout, name)) for name in decl["files"]},
            "stages": {up: _digest(out[up]) for up in decl["stages"]},
        }
        for key in decl.get("derived", ()):
            if key not in derived:
                derived[key] = _digest(DERIVED[key](scene))
            out[stage].setdefault("derived", {})[key] = derived[key]
    return out


def _marker_config(layout: SceneLayout, stage: str) -> dict | None:
    """The config digests a stage's marker records (None: no readable marker)."""
    path = layout.stage_marker(stage)
    try:
        before = (read_json(path).get("inputs") or {}).get("config") if path.is_file() else None
    except ValueError:
        return None
    return before if isinstance(before, dict) else None


def _marked_by_table(before: dict | None, data: dict, config: dict[str, str]) -> dict[str, str] | None:
    """``config`` (path -> digest) as a marker's config digests ``before`` key it, where that marker keyed a whole
    table whose keys the stage now reads one by one (STAGE_INPUTS narrowed) and the table is unchanged since;
    else None."""
    if before is None or set(before) == set(config):
        return None
    tables = [k for k in before if k not in config]
    new = [k for k in config if k not in before]
    split = all(any(k.startswith(f"{t}.") for k in new) for t in tables)  # each old key is a table now read by key
    covered = all(any(k.startswith(f"{t}.") for t in tables) for k in new)
    if not (tables and new and split and covered) or any(_digest(_config_value(data, t)) != before[t] for t in tables):
        return None
    return {k: d for k, d in config.items() if k in before} | {t: before[t] for t in tables}


def _as_marked(before: dict | None, data: dict, config: dict[str, str]) -> dict[str, str]:
    """``config`` as the stage's marker keys it (:func:`_marked_by_table`): such a marker still vouches for the
    keys of its unchanged table, and neither this stage nor the ones after it rerun for the new keying alone
    (until :func:`migrate_markers`, at the start of a build, rewrites it in today's keying)."""
    return _marked_by_table(before, data, config) or config


def migrate_markers(scene: SceneConfig, layout: SceneLayout) -> list[str]:
    """Rewrite the markers that key a whole table still vouched for (:func:`_marked_by_table`) in today's keying,
    and the later markers' record of the fingerprints that changed with them, so that a later change of that
    table reruns only the stages that read the changed key. Returns the stages whose marker was rewritten."""
    data = scene.to_dict()
    moved: dict[str, tuple[str, str]] = {}  # stage -> (old fingerprint, new fingerprint)
    for stage, decl in STAGE_INPUTS.items():
        path = layout.stage_marker(stage)
        try:
            marker = read_json(path) if path.is_file() else None
        except ValueError:
            marker = None
        if not marker or not isinstance(marker.get("inputs"), dict):
            continue
        inputs = dict(marker["inputs"])
        config = {p: _digest(_config_value(data, p)) for p in _config_paths(data, decl)}
        before = inputs.get("config")
        if _marked_by_table(before if isinstance(before, dict) else None, data, config) is not None:
            inputs["config"] = config
        inputs["stages"] = {
            up: moved[up][1] if up in moved and fp == moved[up][0] else fp
            for up, fp in (inputs.get("stages") or {}).items()
        }
        if inputs == marker["inputs"]:
            continue
        old = marker.get("fingerprint")
        marker["inputs"], marker["fingerprint"] = inputs, _digest(inputs)
        write_json(path, marker)
        moved[stage] = (old, marker["fingerprint"])
    return list(moved)


def fingerprint(scene: SceneConfig, layout: SceneLayout, stage: str) -> str:
    """A stage's fingerprint: a digest of exactly the inputs STAGE_INPUTS declares for it."""
    return _digest(all_inputs(scene, layout)[stage])


def _stale_reasons(layout: SceneLayout, stage: str, now: dict[str, dict[str, str]]) -> list[str]:
    """Why a stage's marker does not match its current inputs (empty: it is done)."""
    path = layout.stage_marker(stage)
    if not path.exists():
        return ["not run yet"]
    try:
        marker = read_json(path)
    except ValueError:
        return [f"{layout.rel(path)} is unreadable"]
    if marker.get("fingerprint") == _digest(now):
        return []
    before = marker.get("inputs")
    if not isinstance(before, dict):
        return ["its marker predates input fingerprints"]

    def changed(kind: str) -> list[str]:
        return [k for k, d in now.get(kind, {}).items() if before.get(kind, {}).get(k) != d]

    reasons = [f"config {p} changed" for p in changed("config")]
    reasons += [f"{layout.rel(getattr(layout, n))} changed" for n in changed("files")]
    reasons += [f"inputs of {s} changed" for s in changed("stages")]
    reasons += [f"the {k} it resolves to changed (installed weights)" for k in changed("derived")]
    return reasons or ["its inputs changed"]


def plan(
    scene: SceneConfig,
    layout: SceneLayout,
    *,
    stages: list[str] | None = None,
    overwrite: bool = False,
    only: list[str] | None = None,
) -> list[StagePlan]:
    """Which of the selected stages a build would run, and why; nothing is written.

    A stage runs when ``overwrite``, when it has no marker, when its fingerprint differs from its marker's, or
    when a stage it reads (:func:`upstream`) runs.
    """
    stages = _check_stages(scene, stages, only)
    inputs = all_inputs(scene, layout)
    out: list[StagePlan] = []
    running: list[str] = []
    for stage in stages:
        if only and stage not in only:
            continue
        reasons = ["--overwrite"] if overwrite else _stale_reasons(layout, stage, inputs[stage])
        earlier = next((s for s in running if s in upstream(stage)), None)
        if earlier is not None and reasons != ["not run yet"]:
            reasons.append(f"an earlier stage ({earlier}) runs")
        marker = layout.stage_marker(stage)
        finished = None
        if marker.exists():
            with contextlib.suppress(ValueError):
                finished = read_json(marker).get("finished_at")
        out.append(
            StagePlan(
                stage=stage,
                run=bool(reasons),
                reasons=reasons,
                fingerprint=_digest(inputs[stage]),
                finished_at=finished,
            )
        )
        if reasons:
            running.append(stage)
    return out


def upstream(stage: str) -> set[str]:
    """The stages whose outputs ``stage`` reads, directly or through another stage (STAGE_INPUTS' "stages")."""
    seen: set[str] = set()
    todo = list(STAGE_INPUTS[stage]["stages"])
    while todo:
        s = todo.pop()
        if s not in seen:
            seen.add(s)
            todo.extend(STAGE_INPUTS[s]["stages"])
    return seen


def _check_stages(scene: SceneConfig, stages: list[str] | None, only: list[str] | None) -> list[str]:
    stages = list(stages or scene.build.stages)
    unknown = [s for s in stages + list(only or []) if s not in STAGES]
    if unknown:
        raise ConfigError(f"unknown build stage(s) {unknown}; known: {', '.join(STAGES)}")
    return stages


def _invalidate_after(layout: SceneLayout, stages: list[str], index: int) -> None:
    """A stage that reruns makes the markers of the later stages that read its outputs stale."""
    for later in stages[index + 1 :]:
        if stages[index] in upstream(later):
            layout.stage_marker(later).unlink(missing_ok=True)


def _load_stage(stage: str):
    return importlib.import_module(STAGES[stage])


def run_stage(scene: SceneConfig, layout: SceneLayout, stage: str, *, overwrite: bool = False) -> StageResult:
    """Run one stage (even if it is done, when ``overwrite``) and write its marker."""
    if stage not in STAGES:
        raise ConfigError(f"unknown build stage {stage!r}; known: {', '.join(STAGES)}")
    module = _load_stage(stage)
    inputs = all_inputs(scene, layout)[stage]  # what it reads as it starts
    t0 = time.perf_counter()
    summary = module.run(scene=scene, layout=layout, overwrite=overwrite) or {}
    seconds = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    write_json(
        layout.stage_marker(stage),
        {
            "stage": stage,
            "fingerprint": _digest(inputs),
            "inputs": inputs,
            "finished_at": datetime.now(UTC).isoformat(timespec="seconds"),
            "seconds": round(seconds, 2),
            "peak_rss_mb": round(peak, 1),
            "summary": summary,
        },
    )
    return StageResult(stage=stage, skipped=False, seconds=seconds, peak_rss_mb=peak, summary=summary)


def quiet_colmap(verbose: bool = False) -> None:
    """COLMAP logs every step through glog; keep its warnings and errors only (all with ``-v``)."""
    import pycolmap

    pycolmap.logging.minloglevel = 0 if verbose else 2


def check_inputs(scene: SceneConfig, steps: list[StagePlan]) -> None:
    """Run the up-front check of every stage that will run (a stage module's optional ``check(*, scene)``,
    e.g. ingest's: the sources' folders and files), before anything is written."""
    for step in steps:
        module = _load_stage(step.stage) if step.run else None
        if hasattr(module, "check"):
            module.check(scene=scene)


@contextlib.contextmanager
def scene_log(path: Path, *, verbose: bool = False):
    """Send what native code writes to stderr (COLMAP's glog lines, also from worker processes, libjpeg's
    warnings) and histscene's own log lines to the scene's log file ``path``; the terminal keeps histscene's
    messages. With ``verbose`` nothing is redirected and COLMAP logs everything to the terminal."""
    import pycolmap

    if verbose:
        pycolmap.logging.minloglevel = 0
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path, encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    package = logging.getLogger("histscene")
    sys.stderr.flush()
    saved_fd = os.dup(2)
    terminal = os.fdopen(os.dup(2), "w", buffering=1, encoding="utf-8", errors="backslashreplace")
    old_stderr = sys.stderr
    streams = [h for h in logging.getLogger().handlers if getattr(h, "stream", None) is old_stderr]
    log_fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
    try:
        os.dup2(log_fd, 2)
        sys.stderr = terminal
        for h in streams:
            h.setStream(terminal)
        package.addHandler(handler)
        pycolmap.logging.minloglevel = 0  # every COLMAP line, into the file
        yield
    finally:
        pycolmap.logging.minloglevel = 2
        package.removeHandler(handler)
        handler.close()
        for h in streams:
            h.setStream(old_stderr)
        sys.stderr = old_stderr
        terminal.flush()
        os.dup2(saved_fd, 2)
        for fd in (saved_fd, log_fd):
            os.close(fd)
        terminal.close()


def build(
    scene: SceneConfig,
    layout: SceneLayout,
    *,
    stages: list[str] | None = None,
    overwrite: bool = False,
    only: list[str] | None = None,
    log_file: bool = False,
) -> list[StageResult]:
    """Run the scene's build stages in order; skip those whose inputs are unchanged since they finished.

    ``stages`` defaults to ``scene.build.stages``; ``only`` restricts the run to a subset (still in order);
    ``overwrite`` reruns the selected stages even when done. Which stages run is :func:`plan`'s answer. The
    stages' up-front checks run before the scene folder is made, so a build refused there leaves no folder.
    ``log_file``: COLMAP's and histscene's log lines go to ``layout.log`` (:func:`scene_log`) instead of the
    terminal, unless debug logging is on.
    """
    stages = _check_stages(scene, stages, only)
    migrate_markers(scene, layout)  # markers of an older keying, in today's (nothing reruns for it)
    steps = plan(scene, layout, stages=stages, overwrite=overwrite, only=only)
    check_inputs(scene, steps)
    verbose = log.isEnabledFor(logging.DEBUG)
    quiet_colmap(verbose)
    layout.dir.mkdir(parents=True, exist_ok=True)
    with atomic_path(layout.config) as tmp:
        tmp.write_text(dump_toml(scene))
    with scene_log(layout.log, verbose=verbose) if log_file else contextlib.nullcontext():
        return _run_steps(scene, layout, stages, steps, overwrite=overwrite)


def _run_steps(
    scene: SceneConfig, layout: SceneLayout, stages: list[str], steps: list[StagePlan], *, overwrite: bool
) -> list[StageResult]:
    results: list[StageResult] = []
    reran: set[str] = set()
    for step in steps:
        i = stages.index(step.stage)
        where = f"[{i + 1}/{len(stages)}] {step.stage}"
        if not step.run:
            marker = read_json(layout.stage_marker(step.stage))
            log.info(f"{where}: done earlier ({marker.get('seconds', 0):.1f} s), skipped")
            results.append(
                StageResult(stage=step.stage, skipped=True, seconds=0.0, peak_rss_mb=0.0, summary=marker["summary"])
            )
            continue
        log.info(f"{where} ... ({'; '.join(step.reasons)})")
        _invalidate_after(layout, stages, i)
        # after a stage it reads reran, a stage's partial outputs are stale: redo them whole
        res = run_stage(scene, layout, step.stage, overwrite=overwrite or bool(reran & upstream(step.stage)))
        log.info(f"{where}: finished in {res.seconds:.1f} s")
        results.append(res)
        reran.add(step.stage)
    return results
