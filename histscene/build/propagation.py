"""Joint registration: historic photos not registered directly, through historic photos that are.

Archival photos match each other far better than today's frames: the tracks of a registered photo's PnP inliers
carry over to the photos it matches. A photo's features and correspondences (its "keep": ``kp`` (N, 2) px,
``desc`` (N, 128), ``q``/``pid`` direct correspondences, ``inlier_q``/``inlier_pid`` PnP inliers) are saved in
``registration/work/<image id>.npz`` so that a resumed run can propagate without extracting them again.
"""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from histscene.build.matching import verified_matches
from histscene.build.point_index import PointIndex
from histscene.build.pose_solve import Registration, reprojection, solve_pose
from histscene.config import RegisterConfig
from histscene.layout import atomic_path


def propagate(
    keeps: dict[str, dict],
    records: dict[str, Registration],
    index: PointIndex,
    cfg: RegisterConfig,
    *,
    metric: bool,
    ground_z: float,
    alignment: list | None = None,
) -> int:
    """Joint registration: photos not registered directly, through historic photos that are.

    Archival photos match each other far better than today's frames. For each unregistered photo with
    features in ``keeps`` (from ``register.register_image``), its verified pairwise matches with every registered
    photo carry that photo's PnP inlier tracks (feature -> point3D) over; together with its own direct
    correspondences they go through the same PnP, refinement and acceptance rule. Repeats for
    ``cfg.propagation.rounds`` rounds (a photo registered in one round can anchor others in the next).
    Updates ``records`` and ``keeps`` in place; returns the number of photos newly registered. The record's
    ``provenance`` says ``reached: through historic`` and lists the photos ``via`` which its tracks came.
    ``alignment``: as for :func:`histscene.build.pose_solve.solve_pose`.
    """
    added = 0
    for round_no in range(1, cfg.propagation.rounds + 1):
        sources = {
            i: k
            for i, k in keeps.items()
            if records[i].status == "registered"
            and "inlier_q" in k
            and (records[i].centre_std_m is None or records[i].centre_std_m <= cfg.propagation.anchor_max_centre_std_m)
            and (
                records[i].rotation_std_deg is None
                or records[i].rotation_std_deg <= cfg.propagation.anchor_max_rotation_std_deg
            )
        }  # only well-determined poses anchor others: an imprecise pose's inliers hold wrong tracks
        targets = [i for i, k in keeps.items() if records[i].status != "registered" and len(k.get("kp", ()))]
        if not sources or not targets:
            break
        new = 0
        for target in tqdm(targets, desc=f"propagate round {round_no}", unit="img", disable=None):
            t = keeps[target]
            pairs = set(zip(t.get("q", []), t.get("pid", []), strict=True))
            n_direct = len(pairs)
            via = {}
            for source, src in sources.items():
                # only the source's inlier features carry tracks: match against those
                s_kp, s_desc = src["kp"][src["inlier_q"]], src["desc"][src["inlier_q"]]
                ti, si, _ = verified_matches(t["kp"], t["desc"], s_kp, s_desc, cfg)
                carried = [(int(a), int(src["inlier_pid"][b])) for a, b in zip(ti, si, strict=True)]
                if len(carried) >= cfg.min_pair_inliers:
                    via[source] = len(carried)
                    pairs.update(carried)
            if not via:
                continue
            arr = np.array(sorted(pairs))
            old = records[target]
            rec = Registration(
                width=old.width, height=old.height, feature_scale=old.feature_scale, num_features=old.num_features,
                num_matches=old.num_matches,
            )  # fmt: skip
            probe: dict = {}
            rec = solve_pose(
                rec, t["kp"], arr[:, 0], arr[:, 1], index, cfg,
                metric=metric, ground_z=ground_z, keep=probe, alignment=alignment,
            )  # fmt: skip
            rec.direct_correspondences = n_direct
            rec.via = via
            if rec.status == "registered":
                # anchoring validated: the photo's own matches to the contemporary model must agree
                support = direct_support(rec, t, index, cfg)
                rec.direct_inliers = support
                if support < cfg.propagation.min_direct_inliers:
                    rec.status, rec.tier = "refused", None
                    rec.failure_reason = (
                        f"refused: only {support} of its direct 2D-3D matches agree with the pose reached through "
                        f"historic photos (need ≥ {cfg.propagation.min_direct_inliers})"
                    )
            if rec.status == "registered":
                t.update(probe)
                records[target] = rec
                new += 1
            elif records[target].propagation_failure is None:
                records[target].propagation_failure = rec.failure_reason
        added += new
        if new == 0:
            break
    return added


def direct_support(rec: Registration, keep: dict, index: PointIndex, cfg: RegisterConfig) -> int:
    """How many of a photo's direct 2-D/3-D correspondences reproject within ``cfg.max_error_px`` of a pose."""
    q, pid = np.asarray(keep.get("q", []), int), np.asarray(keep.get("pid", []), int)
    if len(q) == 0:
        return 0
    f, cx, cy = rec.params
    err = reprojection(rec.pose(), f, cx, cy, np.array([index.xyz[p] for p in pid]), keep["kp"][q])
    return int((err <= cfg.max_error_px).sum())


def save_keep(path, keep: dict) -> None:
    """A photo's features and PnP inliers (for propagation on a resumed run), written atomically."""
    if "kp" not in keep:
        return
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **{k: np.asarray(v) for k, v in keep.items()})


def load_keep(path) -> dict | None:
    """A photo's saved features and correspondences (:func:`save_keep`), or None when absent or damaged."""
    if not path.exists():
        return None
    try:
        with np.load(path) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError):
        return None  # damaged: the photo takes no part in propagation
