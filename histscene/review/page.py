"""The static review page (``layout.review_page``): one card per registered historic image."""

from __future__ import annotations

import json
import logging
import math
from importlib import resources

import pandas as pd

from histscene.layout import SceneLayout, atomic_path
from histscene.review import decisions as dec

log = logging.getLogger(__name__)

CARD_FIELDS = (
    "image_id", "status", "message", "grad_ncc", "edge_f1", "edge_tolerance_px", "ssim_grey", "render_coverage",
    "num_points_in_view", "reproj_error_px", "reproj_num_observed", "reproj_source", "prescreen",
    "prescreen_reason",
)  # fmt: skip


REGISTRATION_FIELDS = ("tier", "sigma_center_m", "sigma_rotation_deg")  # from registration/historic.parquet


def _clean(v):
    if isinstance(v, float) and math.isnan(v):
        return None
    if hasattr(v, "item"):
        return _clean(v.item())
    return v


def page_data(layout: SceneLayout) -> dict:
    """What the page shows: cards (diagnostics, overlays, provenance), current decisions, unregistered ids."""
    if not layout.validation.exists():
        raise FileNotFoundError(f"{layout.validation}: no diagnostics (run `histscene validate-poses` first)")
    table = pd.read_parquet(layout.validation)
    hist = table[table["role"] == "historic"]
    cards = []
    for r in hist.to_dict("records"):
        card = {k: _clean(r.get(k)) for k in CARD_FIELDS}
        for k in ("overlay_points", "overlay_compare"):
            p = r.get(k)
            # the page sits in the validation folder; overlays are linked relative to it
            card[k] = layout.abs(p).relative_to(layout.review_page.parent).as_posix() if isinstance(p, str) else None
        try:
            card["provenance"] = json.loads(r.get("provenance") or "{}")
        except json.JSONDecodeError:
            card["provenance"] = {"raw": r.get("provenance")}
        cards.append(card)
    try:
        doc = dec.load(layout)
    except ValueError as err:
        log.error("%s; the page starts without saved decisions", err)
        doc = dec.empty(layout.name)
    not_registered = []
    if layout.registration.exists():
        reg = pd.read_parquet(layout.registration)
        not_registered = sorted(reg.loc[reg["status"] != "registered", "image_id"].astype(str))
        # the registration tier and calibrated σ of each pose (absent in tables from before tiers)
        by_id = reg.set_index(reg["image_id"].astype(str))
        for card in cards:
            row = by_id.loc[card["image_id"]] if card["image_id"] in by_id.index else None
            for k in REGISTRATION_FIELDS:
                card[k] = _clean(row[k]) if row is not None and k in by_id.columns else None
    renderer = ", ".join(sorted(set(table["renderer"].dropna().astype(str)))) or "none"
    return {"scene": layout.name, "renderer": renderer, "cards": cards, "decisions": doc,
            "not_registered": not_registered}  # fmt: skip


def render_page(data: dict) -> str:
    """The page's HTML with ``data`` embedded (JSON inside a script element, '</' escaped)."""
    template = (resources.files("histscene.review") / "review_template.html").read_text()
    blob = json.dumps(data, allow_nan=False).replace("</", "<\\/")
    return template.replace("/*__DATA__*/", blob)


def write_review_page(layout: SceneLayout) -> str:
    """Write ``layout.review_page`` atomically; returns its path."""
    html = render_page(page_data(layout))
    with atomic_path(layout.review_page, suffix=".html") as tmp:
        tmp.write_text(html)
    return str(layout.review_page)
