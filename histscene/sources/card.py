"""The dataset card of a scene: counts (the paper's Table 1 columns), licences, and every image's credit."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from histscene.config import SceneConfig
from histscene.layout import ROLES, SceneLayout, atomic_path, read_json


def _manifests(layout: SceneLayout) -> pd.DataFrame:
    """The merged manifests when the ingest stage wrote them, else the raw per-source ones."""
    frames = [pd.read_parquet(layout.manifest(r)) for r in ROLES if layout.manifest(r).exists()]
    if not frames:
        raw = layout.raw_manifest("x").parent
        frames = [pd.read_parquet(p) for p in sorted(raw.glob("*.parquet"))] if raw.exists() else []
    if not frames:
        raise FileNotFoundError(
            f"{layout.dir}: no manifests yet; run `histscene manifests {layout.name}` or "
            f"`histscene build {layout.name}` first"
        )
    return pd.concat(frames, ignore_index=True).sort_values("image_id", kind="stable")


def _md(v) -> str:
    if v is None or (isinstance(v, float) and pd.isna(v)) or v is pd.NA:
        return "—"
    return str(v).replace("|", "\\|").replace("\n", " ")


def _tier_lines(splits: dict | None) -> list[str]:
    """The test set by registration tier (splits.json -> test_tiers; none for splits written before tiers)."""
    tiers = (splits or {}).get("test_tiers")
    if not tiers:
        return []
    n = {t: sum(v == t for v in tiers.values()) for t in ("exact", "coarse")}
    none = sum(v is None for v in tiers.values())
    return [
        "## Ground-truth tiers (test images)",
        "",
        "| exact | coarse | no σ |",
        "|---:|---:|---:|",
        f"| {n['exact']} | {n['coarse']} | {none} |",
        "",
        "Each test pose carries a calibrated σ (`sigma_center_m`, metres in ENU; `sigma_rotation_deg`, degrees; "
        "the GPS alignment's spread included) in `gt/test.json`; the evaluator judges a query only at thresholds "
        "of at least 3σ. The tier says how well the photo is registered in the model (its σ without the "
        "alignment's term): `exact` within the exact bounds of `[build.register.acceptance]` (1 m, 1° by "
        "default), `coarse` within the coarse ones (docs/REGISTRATION.md, docs/EVALUATION.md).",
        "",
    ]


def render_card(scene: SceneConfig, layout: SceneLayout) -> str:
    """The card's Markdown text."""
    df = _manifests(layout)
    splits = read_json(layout.splits) if layout.splits.exists() else None
    n_c = int((df["role"] == "contemporary").sum())
    n_h = int((df["role"] == "historic").sum())
    test = len(splits["test"]) if splits else None
    train = len(splits["train"]) if splits else None
    how = (splits.get("how") or {}).get("test") if splits else None
    lines = [
        f"# Dataset card: {scene.title or scene.name}",
        "",
        f"Scene `{scene.name}`; ENU origin {scene.origin.lat:.6f}° N, {scene.origin.lon:.6f}° E (WGS84), "
        f"{scene.origin.alt:.1f} m ellipsoidal height. Historic means dated before "
        f"{scene.historic_before_year}.",
        "",
        "## Counts (images)",
        "",
        "| contemporary | historic | pose-validated test | training |",
        "|---:|---:|---:|---:|",
        f"| {n_c} | {n_h} | {_md(test)} | {_md(train)} |",
        "",
        ("Test-set rule: " + how) if how else "Splits not built yet (`histscene build`): test/training unknown.",
        "",
        *_tier_lines(splits),
        "## Images per source and licence",
        "",
        "| source | role | licence | images |",
        "|---|---|---|---:|",
    ]
    g = df.groupby(["source", "role", "licence"], dropna=False).size().reset_index(name="n")
    for _, r in g.iterrows():
        lines.append(f"| {_md(r['source'])} | {_md(r['role'])} | {_md(r['licence'])} | {int(r['n'])} |")
    lines += [
        "",
        "## Attribution",
        "",
        "Every image, with the credit its licence requires. Images keep their own licences; the dataset's "
        "annotations do not change them.",
        "",
        "| image id | creator | source | licence | link |",
        "|---|---|---|---|---|",
    ]
    import json

    for _, r in df.iterrows():
        extra = {}
        if isinstance(r.get("extra"), str):
            try:
                extra = json.loads(r["extra"])
            except ValueError:
                extra = {}
        link = extra.get("link") or r.get("url")
        lic = _md(r.get("licence"))
        if isinstance(r.get("licence_url"), str):
            lic = f"[{lic}]({r['licence_url']})"
        lines.append(
            f"| {_md(r['image_id'])} | {_md(r.get('creator'))} | {_md(r['source'])} | {lic} | "
            f"{f'<{link}>' if isinstance(link, str) else '—'} |"
        )
    return "\n".join(lines) + "\n"


def write_dataset_card(scene: SceneConfig, layout: SceneLayout) -> Path:
    """Write ``layout.dataset_card`` (atomically) and return its path."""
    text = render_card(scene, layout)
    with atomic_path(layout.dataset_card) as tmp:
        tmp.write_text(text)
    return layout.dataset_card
