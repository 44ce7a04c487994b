"""Table 3 of the paper: per-scene means of gradient NCC, Edge F1 and grey SSIM, modern vs historic."""

from __future__ import annotations

import math

import pandas as pd

from histscene.layout import SceneLayout

METRICS = (("grad_ncc", "Gradient NCC"), ("edge_f1", "Edge F1"), ("ssim_grey", "SSIM (grey)"))
ROLES = (("contemporary", "Modern"), ("historic", "Historic"))


def table3_rows(layouts: list[SceneLayout], historic: str = "all") -> list[dict]:
    """One row per scene: mean of each metric per role over images with a score, counts and renderers.

    ``historic``: ``all`` registered historic images, or ``accepted`` (only those accepted in review).
    """
    from histscene.review.decisions import accepted_ids

    rows = []
    for layout in layouts:
        if not layout.validation.exists():
            raise FileNotFoundError(f"{layout.validation}: no diagnostics for scene {layout.name!r}")
        t = pd.read_parquet(layout.validation)
        if historic == "accepted":
            keep = set(accepted_ids(layout) or [])
            t = t[(t["role"] != "historic") | t["image_id"].isin(keep)]
        row = {"scene": layout.name, "renderer": ", ".join(sorted(set(t["renderer"].dropna().astype(str))))}
        for role, _ in ROLES:
            sub = t[t["role"] == role]
            row[f"n_{role}"] = int(sub["edge_f1"].notna().sum()) if "edge_f1" in sub else 0
            for m, _ in METRICS:
                row[f"{m}_{role}"] = float(sub[m].mean()) if m in sub and sub[m].notna().any() else float("nan")
        rows.append(row)
    return rows


def _f(v: float) -> str:
    return "–" if math.isnan(v) else f"{v:.3f}"


def to_markdown(rows: list[dict]) -> str:
    """Markdown table in the leaderboard style (three decimals, one row per scene)."""
    head = (
        "| Scene | " + " | ".join(f"{label} {r}" for _, label in METRICS for _, r in ROLES) + " | n (M/H) | renderer |"
    )
    sep = "|---|" + "---:|" * (len(METRICS) * len(ROLES)) + "---:|---|"
    lines = [head, sep]
    for row in rows:
        cells = [_f(row[f"{m}_{role}"]) for m, _ in METRICS for role, _ in ROLES]
        n = f"{row['n_contemporary']}/{row['n_historic']}"
        lines.append(f"| {row['scene']} | " + " | ".join(cells) + f" | {n} | {row['renderer']} |")
    return "\n".join(lines) + "\n"


def to_latex(rows: list[dict]) -> str:
    """LaTeX tabularx body shaped like the paper's Table 3."""
    out = [
        r"\begin{tabularx}{\textwidth}{Xcccccc}",
        r"\hline",
        " & " + " & ".join(rf"\multicolumn{{2}}{{c}}{{{label}}}" for _, label in METRICS) + r" \\",
        r"\cline{2-7}",
        "Scene & " + " & ".join(r for _ in METRICS for _, r in ROLES) + r" \\",
        r"\hline",
    ]
    for row in rows:
        cells = [_f(row[f"{m}_{role}"]).replace("–", "--") for m, _ in METRICS for role, _ in ROLES]
        out.append(row["scene"].replace("_", r"\_") + " & " + " & ".join(cells) + r" \\")
    out += [r"\hline", r"\end{tabularx}"]
    return "\n".join(out) + "\n"
