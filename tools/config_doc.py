"""Regenerate docs/CONFIG.md from the config dataclasses (their field comments are the documentation).

python tools/config_doc.py
"""

from __future__ import annotations

import dataclasses
import inspect
import re
from pathlib import Path

from histscene import config as C
from histscene.sources.local import LocalOptions

ROOT = Path(__file__).resolve().parents[1]


def table(cls, title: str) -> str:
    body = inspect.getsource(cls)
    lines = [f"### {title}", ""]
    if cls.__doc__ and not cls.__doc__.startswith(cls.__name__ + "("):
        lines += [" ".join(cls.__doc__.split()), ""]
    lines += ["| key | default | meaning |", "|---|---|---|"]
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            default = repr(f.default)
        elif f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
            if dataclasses.is_dataclass(value):
                continue  # a sub-table, documented on its own
            default = repr(value)
        else:
            default = "required"
        if f.name in ("sources", "build", "origin"):
            continue
        m = re.search(rf"^\s+{f.name}:[^\n]*?#\s*(.*)$", body, re.M)
        meaning = (m.group(1) if m else "").replace("|", "\\|")
        lines.append(f"| `{f.name}` | `{default}` | {meaning} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    demo = (ROOT / "histscene/scenes/demo.toml").read_text().strip()
    parts = [
        "# Scene configs",
        "",
        "A scene is described by a TOML file: the built-in ones live in `histscene/scenes/*.toml`",
        "(`histscene scenes` lists them); `histscene build path/to/scene.toml` builds your own. The resolved config",
        "(defaults filled in) is saved as `config.toml` in the scene folder. Unknown keys and wrong types are errors",
        "that name the key; a mode string (`pairing`, `mapper`, `mapper_preset`, `features`, `preprocess`, `matching`,",
        "`learned.device`, `build.neural.preset`, `build.validate.renderer`) is checked against its choices when the",
        "config loads. A key of an older, flat layout (`known_pose_*`, `learned_*`, the panorama and rig settings",
        "`pano_*`, `sibling_min_inliers` ..., `pose_priors`, `prior_*`, `spatial_*`, `guided_*`, the acceptance",
        "rule's thresholds, `propagate`) is refused with a message naming its table and key now. What the settings",
        "were measured to do is in",
        "[REGISTRATION.md](REGISTRATION.md#settings-and-their-measured-effect) and [VALIDATION.md](VALIDATION.md).",
        "This page is generated from the config dataclasses by `python tools/config_doc.py`.",
        "",
        "```toml",
        demo,
        "```",
        "",
        "A stage reruns when something it reads changes, and every stage that reads its outputs (directly or through",
        "another stage) then reruns too; the target filter, which reads only the manifests, stays done when the",
        "registration reruns. What each stage reads is declared in `STAGE_INPUTS` beside the stage list",
        "(`histscene/build/pipeline.py`): its config sections (`[[sources]]` and the scene's origin and area for",
        'ingest, `[build.<stage>]` for the others; reconstruct with `features = "auto"` or `"aliked-lightglue"`',
        "also reads the learned features' settings of `[build.register.learned]` (`weights_dir`, `device`,",
        "`max_keypoints`, `max_side`), so changing `build.register.learned.max_keypoints` then rebuilds the model,",
        "while with SIFT it does not), the earlier stages whose outputs it reads, and",
        "scene files no stage writes (split reads `validation/decisions.json`, so `histscene review --reject ID`",
        "makes the next build redo split and audit). `histscene build SCENE --dry-run` and `histscene status SCENE`",
        "list which stages would run and why, without running or writing anything:",
        "",
        "```",
        "$ histscene status demo",
        "ingest       done (2026-12-17T20:01:12+00:00; inputs unchanged), skipped",
        "...",
        "split        runs: validation/decisions.json changed",
        "audit        runs: inputs of split changed; an earlier stage (split) runs",
        "```",
        "",
        "Options of the remote sources (`mapillary`, `europeana`,",
        "`commons`) are in [SOURCES.md](SOURCES.md); those of `demo` and `local` are below.",
        "",
        "## Reference",
        "",
        table(C.SceneConfig, "`[scene]`"),
        table(C.Origin, "`[scene.origin]`"),
        table(C.Area, "`[scene.area]`"),
        table(C.SourceConfig, "`[[sources]]`"),
        table(C.BuildConfig, "`[build]`"),
        table(C.ReconstructConfig, "`[build.reconstruct]`"),
        table(C.PanoConfig, "`[build.reconstruct.pano]`"),
        table(C.PriorsConfig, "`[build.reconstruct.priors]`"),
        table(C.SpatialConfig, "`[build.reconstruct.spatial]`"),
        table(C.KnownPosesConfig, "`[build.reconstruct.known_poses]`"),
        table(C.ReconstructLearnedConfig, "`[build.reconstruct.learned]`"),
        table(C.AlignConfig, "`[build.align]`"),
        table(C.RegisterConfig, "`[build.register]`"),
        table(C.AcceptanceConfig, "`[build.register.acceptance]`"),
        table(C.UncertaintyConfig, "`[build.register.uncertainty]`"),
        table(C.GuidedConfig, "`[build.register.guided]`"),
        table(C.PropagationConfig, "`[build.register.propagation]`"),
        table(C.JointConfig, "`[build.register.joint]`"),
        table(C.LearnedConfig, "`[build.register.learned]`"),
        table(C.FilterConfig, "`[build.filter]`"),
        table(C.ValidateConfig, "`[build.validate]`"),
        table(C.DiagnosticsConfig, "`[build.validate.diagnostics]`"),
        table(C.PrescreenConfig, "`[build.validate.prescreen]`"),
        table(C.NeuralConfig, "`[build.neural]`"),
        "### `[sources.options]` of the `demo` source",
        "",
        "| key | default | meaning |",
        "|---|---|---|",
        "| `preset` | `'default'` | `tiny` (tests: 24 + 8 images) or `default` (100 contemporary + 40 historic) |",
        "| `seed` | `0` | every random choice of the generator: the same seed gives byte-identical images and truth |",
        "",
        table(LocalOptions, "`[sources.options]` of the `local` source"),
    ]
    (ROOT / "docs/CONFIG.md").write_text("\n".join(parts))


if __name__ == "__main__":
    main()
