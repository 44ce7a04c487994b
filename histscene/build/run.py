"""``histscene build``: resolve a scene, run its pipeline, print where everything is."""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

import numpy as np

from histscene.build.learned.choice import scene_choice
from histscene.build.pipeline import StagePlan, build, plan
from histscene.config import (
    ConfigError,
    Origin,
    SceneConfig,
    SourceConfig,
    builtin_scenes,
    get_scene_config,
    load_config,
)
from histscene.layout import SceneLayout, read_json, resolve_root

log = logging.getLogger("histscene.build")


def local_scene_config(name: str, *, contemporary: Path, historic: Path, gps: Path | None) -> SceneConfig:
    """A scene config for a user's own folders; the ENU origin is the mean GPS position when there is one."""
    from histscene.sources.local import read_gps

    origin = Origin(lat=0.0, lon=0.0, alt=0.0)
    if gps is not None:
        g = read_gps(Path(gps))
        origin = Origin(lat=float(np.mean(g["lat"])), lon=float(np.mean(g["lon"])), alt=0.0)
    options = {"contemporary": str(Path(contemporary).resolve()), "historic": str(Path(historic).resolve())}
    if gps is not None:
        options["gps"] = str(Path(gps).resolve())
    return SceneConfig(
        name=name,
        title=f"{name} (own photos{'' if gps else ', no GPS: non-metric'})",
        origin=origin,
        sources=[SourceConfig(kind="local", role="both", options=options)],
    )


def resolve_scene(
    scene: str,
    *,
    root=None,
    contemporary: Path | None = None,
    historic: Path | None = None,
    gps: Path | None = None,
) -> SceneConfig:
    if contemporary is not None or historic is not None:
        if contemporary is None or historic is None:
            raise ConfigError("own photos need both --contemporary DIR and --historic DIR")
        return local_scene_config(scene, contemporary=contemporary, historic=historic, gps=gps)
    if scene not in builtin_scenes() and not scene.endswith(".toml"):
        saved = SceneLayout.of(scene, root).config
        if saved.exists():  # a scene built earlier from own folders: reuse its resolved config
            return load_config(saved)
    return get_scene_config(scene)


def configure_scene(
    scene: str,
    *,
    root=None,
    contemporary: Path | None = None,
    historic: Path | None = None,
    gps: Path | None = None,
    naive: bool = False,
    features: str | None = None,
) -> tuple[SceneConfig, SceneLayout]:
    """The scene config a build would use (command-line overrides applied) and its folder.

    ``features``: local features of the reconstruct (known-pose scenes) and register stages, overriding the
    config's (``sift`` or ``aliked-lightglue``).
    """
    cfg = resolve_scene(scene, root=root, contemporary=contemporary, historic=historic, gps=gps)
    if naive:
        cfg.build.register = dataclasses.replace(cfg.build.register, naive=True)
    if features:
        cfg.build.register = dataclasses.replace(cfg.build.register, features=features)
        # SIFT tracks for sift+learned; auto resolves both stages against the installed weights
        recon = features if features in ("aliked-lightglue", "auto") else "sift"
        cfg.build.reconstruct = dataclasses.replace(cfg.build.reconstruct, features=recon)
    return cfg, SceneLayout(resolve_root(root) / cfg.name)


def format_plan(steps: list[StagePlan]) -> str:
    """One line per stage: whether a build would run it, and why."""
    lines = []
    for s in steps:
        if s.run:
            lines.append(f"{s.stage:<12} runs: {'; '.join(s.reasons)}")
        else:
            lines.append(f"{s.stage:<12} done ({s.finished_at or 'finished'}; inputs unchanged), skipped")
    return "\n".join(lines)


def scene_status(
    scene: str,
    *,
    root=None,
    stages: list[str] | None = None,
    only: list[str] | None = None,
    overwrite: bool = False,
    **overrides,
) -> list[StagePlan]:
    """Print which stages ``histscene build SCENE`` would run and why; nothing is written."""
    cfg, layout = configure_scene(scene, root=root, **overrides)
    steps = plan(cfg, layout, stages=stages, only=only, overwrite=overwrite)
    state = "" if layout.dir.exists() else " (no scene folder yet)"
    print(f"histscene build {cfg.name} -> {layout.dir}{state}")
    print(format_plan(steps))
    return steps


def build_scene(
    scene: str,
    *,
    root=None,
    overwrite: bool = False,
    only: list[str] | None = None,
    stages: list[str] | None = None,
    **overrides,
) -> dict:
    """Build one scene folder under ``root`` and print a summary; returns {stage: summary}.

    ``overrides``: the keyword arguments of :func:`configure_scene` (own folders, ``naive``, ``features``).
    """
    cfg, layout = configure_scene(scene, root=root, **overrides)
    t0 = time.perf_counter()
    print(f"histscene build {cfg.name} -> {layout.dir} (COLMAP's log: {layout.log.name} there; all of it here with -v)")
    choice = scene_choice(cfg)
    print(f"features: register {choice.register}" + (f" (auto; weights in {choice.weights_dir})" if
          choice.requested_register == "auto" and choice.weights_installed else ""))  # fmt: skip
    if choice.warning:
        print(f"WARNING: {choice.warning}")
    results = build(cfg, layout, stages=stages, overwrite=overwrite, only=only, log_file=True)
    total = time.perf_counter() - t0
    print()
    print(f"{'stage':<12} {'time (s)':>9} {'peak RSS (MiB)':>15}")
    for r in results:
        print(f"{r.stage:<12} {'skipped' if r.skipped else f'{r.seconds:9.1f}':>9} {r.peak_rss_mb:15.0f}")
    print(f"{'total':<12} {total:9.1f}")
    summaries = {r.stage: r.summary for r in results}
    if "audit" in summaries and layout.audit.exists():
        from histscene.build.audit import format_audit

        print()
        print(format_audit(read_json(layout.audit)))
    if choice.warning:
        print(f"\nWARNING: {choice.warning}")
    heading = (
        (read_json(layout.reconstruct_report).get("heading_check") or {}) if layout.reconstruct_report.exists() else {}
    )
    if heading.get("flagged"):
        print(
            f"\nWARNING: the contemporary model's frames face {heading['p90_deg']:.1f}° (p90 over {heading['frames']} "
            f"frames) from their recorded headings, beyond the {heading['bound_p90_deg']:g}° bound "
            "(build.reconstruct.known_poses.max_heading_drift_deg): the rig rotations drifted; see "
            f"{layout.rel(layout.reconstruct_report)} heading_check"
        )
    if layout.stats.exists():
        s = read_json(layout.stats)
        print()
        print(
            f"Dataset: {s['contemporary']} contemporary, {s['historic']} historic, test {s['test']}, "
            f"train {s['train']}, targets {s['targets']}" + ("" if s["metric"] else "  [NON-METRIC: model units]")
        )
    print()
    print("Outputs:")
    for label, path in (
        ("manifests", layout.manifest("contemporary").parent),
        ("SfM model (ENU)", layout.enu_model_dir),
        ("alignment", layout.alignment),
        ("registration", layout.registration),
        ("target filter", layout.targets_report),
        ("validation", layout.validation),
        ("review page", layout.review_page),
        ("splits", layout.splits),
        ("ground truth", layout.ground_truth("test")),
        ("audit", layout.audit),
    ):
        if path.exists():
            print(f"  {label:<16} {path}")
    if layout.review_page.exists():
        print(f"\nReview the historic poses: histscene review {cfg.name} --serve" + (f" --root {root}" if root else ""))
    return summaries
