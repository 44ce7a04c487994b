"""The ``demo`` source: the procedural landmark rendered at known poses (offline, deterministic).

Options (``[sources.options]``): ``preset`` (a key of histscene.demo.PRESETS, default ``default``) and
``seed`` (int, default 0). Images go to ``layout.images_dir(role)/<image_id>.jpg``; the exact poses and
intrinsics go to the truth folder (``layout.truth_dir``), which no build stage reads.
"""

from __future__ import annotations

import pandas as pd

from histscene.config import SceneConfig, SourceConfig
from histscene.demo.generate import PRESETS, generate
from histscene.errors import HistsceneError
from histscene.layout import ROLES, SceneLayout
from histscene.sources import manifest_frame

OPTIONS = {"preset": str, "seed": int}  # option name -> type


def _options(source: SourceConfig) -> dict:
    opts = {"preset": "default", "seed": 0}
    for key, value in source.options.items():
        if key not in OPTIONS:
            raise HistsceneError(f"demo source: unknown option {key!r}; known: {', '.join(OPTIONS)}")
        if OPTIONS[key] is int and (isinstance(value, bool) or not isinstance(value, int)):
            raise HistsceneError(f"demo source: option 'seed' must be an integer, got {value!r}")
        if OPTIONS[key] is str and not isinstance(value, str):
            raise HistsceneError(f"demo source: option {key!r} must be a string, got {value!r}")
        opts[key] = value
    if opts["preset"] not in PRESETS:
        raise HistsceneError(f"demo source: unknown preset {opts['preset']!r}; known: {', '.join(PRESETS)}")
    return opts


def ingest(*, scene: SceneConfig, source: SourceConfig, layout: SceneLayout, overwrite: bool = False) -> pd.DataFrame:
    """Render (or reuse) the demo images and return their manifest rows, both roles unless ``source.role``."""
    opts = _options(source)
    roles = ROLES if source.role == "both" else (source.role,)
    rows = generate(
        layout=layout,
        origin=(scene.origin.lat, scene.origin.lon, scene.origin.alt),
        preset_name=opts["preset"],
        seed=opts["seed"],
        roles=roles,
        overwrite=overwrite,
    )
    return manifest_frame(rows)
