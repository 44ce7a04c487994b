"""The automatic pre-screen: proposes accept / reject from the diagnostics; a person's decision wins.

Thresholds are in ``PrescreenConfig``; how they respond to known pose errors is measured by
benchmark/bench_validate.py on the demo (docs/VALIDATION.md has the numbers and their limits).
"""

from __future__ import annotations

import math

from histscene.config import PrescreenConfig


def prescreen(row: dict, config: PrescreenConfig) -> tuple[str, str]:
    """Proposed (decision, reason) for one diagnostics row (keys as in the validation table)."""
    if row.get("status") != "ok":
        return "reject", f"not checkable: {row.get('status')} ({row.get('message') or 'no detail'})"
    failed = []
    if row["num_points_in_view"] < config.min_points_in_view:
        failed.append(f"{row['num_points_in_view']} sparse points in view < {config.min_points_in_view}")
    if not row["render_coverage"] >= config.min_render_coverage:
        failed.append(f"render covers {row['render_coverage']:.1%} < {config.min_render_coverage:.0%}")
    if not _ge(row.get("edge_f1"), config.min_edge_f1):
        failed.append(f"edge F1 {_fmt(row.get('edge_f1'))} < {config.min_edge_f1}")
    if not _ge(row.get("grad_ncc"), config.min_grad_ncc):
        failed.append(f"gradient NCC {_fmt(row.get('grad_ncc'))} < {config.min_grad_ncc}")
    err = row.get("reproj_error_px")
    if err is not None and not math.isnan(err) and err > config.max_reproj_error_px:
        failed.append(f"mean reprojection error {err:.2f} px > {config.max_reproj_error_px} px")
    if failed:
        return "reject", "; ".join(failed)
    return "accept", "all pre-screen checks passed"


def _ge(value, threshold: float) -> bool:
    return value is not None and not math.isnan(value) and value >= threshold


def _fmt(value) -> str:
    return "n/a" if value is None or math.isnan(value) else f"{value:.3f}"
