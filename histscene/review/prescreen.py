"""The automatic pre-screen: proposes accept / reject from the diagnostics; a person's decision wins.

Thresholds are in ``PrescreenConfig``; how they respond to known pose errors is measured by
benchmark/bench_validate.py on the demo (docs/VALIDATION.md has the numbers and their limits).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(kw_only=True)
class PrescreenConfig:
    min_points_in_view: int = 30  # fewer sparse points than this cannot support a pose check
    min_render_coverage: float = 0.05  # share of the image the render must cover to compare anything
    # The two image thresholds were fitted on the built demo's perturbation study (benchmark/bench_validate.py):
    # on 6 of its 12 historic images, the highest recall of (1 deg, 0.5 m) poses at precision >= 0.9; on the
    # other 6 they gave precision 0.95, recall 0.59 (sparse renderer). Gradient NCC is the more pose-sensitive.
    min_edge_f1: float = 0.275
    min_grad_ncc: float = 0.05
    max_reproj_error_px: float = 4.0  # when tracks exist: mean error of observed points (PnP gate is 8 px)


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
