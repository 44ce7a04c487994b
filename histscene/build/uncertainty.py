"""Calibrated uncertainty of a registered historic pose: rotation σ (degrees) and camera-centre σ (metres, ENU).

The refinement's covariance (refine.py) knows only the 2-D noise of the inliers under a locally linear model.
It misses what the correspondences share (errors of the model's points, the focal-length / distance trade-off
of narrow views) and the GPS alignment that puts the whole model into ENU. The calibrated σ combines three
terms, each a root-mean-square deviation (the root of a covariance's trace, so that the true error — the
centre's distance or the rotation's geodesic angle — is compared with one number whatever the shape):

- ``covariance``: the refinement's σ (its largest axis, as the record's ``centre_std_m``, ``rotation_std_deg``);
- ``bootstrap``: the spread of the pose re-solved (PnP with unknown focal, then the same refinement) on
  ``samples`` resamplings of the inliers with replacement, seeded: it sees the residuals as they are,
  outlying points and non-linearity included;
- ``alignment``: the spread of the pose under the GPS alignment re-fitted on resamplings of its GPS inliers
  (:func:`bootstrap_alignment`, written by the align stage to ``alignment.json`` → ``bootstrap``).

σ = inflation × sqrt(max(covariance, bootstrap)² + alignment²), the inflation per component (centre,
rotation) from ``[build.register.uncertainty]``, fitted on the demo's exact truth and documented in
docs/REGISTRATION.md ("Calibrated σ and tiers"). That is the σ of the published pose (ENU), which the ground
truth carries. The same without the alignment term, inflation × max(covariance, bootstrap), is the σ within the
model: how well the photo is registered, which the acceptance rule and the tiers judge (the alignment is shared
by every photo of a scene, and no photo can improve it). :func:`calibrated_sigma` is the one entry point: a
joint solution of several photos can call it with its own inliers and covariance.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from histscene.build.refine import pnp_unknown_focal, refine_pose_intrinsics
from histscene.geometry import Pose, Sim3, rotation_between, umeyama, up_from_cameras

if TYPE_CHECKING:
    from histscene.config import UncertaintyConfig


@dataclass(frozen=True)
class Spread:
    """A root-mean-square deviation of a pose: camera centre (model units: metres in ENU) and rotation (°)."""

    centre_m: float
    rotation_deg: float


@dataclass(frozen=True)
class Sigma:
    """A pose's calibrated σ and the terms it was made from (each a :class:`Spread`, None where not used)."""

    centre_m: float  # calibrated camera-centre σ in the published frame, model units (metres in ENU)
    rotation_deg: float  # calibrated rotation σ in the published frame, degrees
    model_centre_m: float  # calibrated centre σ within the model (no alignment term): the tiers judge it
    model_rotation_deg: float  # calibrated rotation σ within the model (no alignment term), degrees
    covariance: Spread
    bootstrap: Spread | None
    alignment: Spread | None

    def to_json(self) -> dict:
        """The terms as the registration record stores them (``sigma_terms``)."""

        def spread(s: Spread | None):
            return None if s is None else {"centre_m": s.centre_m, "rotation_deg": s.rotation_deg}

        return {k: v for k, v in (("covariance", spread(self.covariance)), ("bootstrap", spread(self.bootstrap)),
                                  ("alignment", spread(self.alignment))) if v is not None}  # fmt: skip


def rms_spread(centres: np.ndarray, rotations: np.ndarray, ref_rotation: np.ndarray) -> Spread:
    """RMS deviation of sampled centres (B, 3) and cam_from_world rotations (B, 3, 3) about their mean."""
    c = centres - centres.mean(0)
    rv = Rotation.from_matrix(rotations @ ref_rotation.T).as_rotvec()
    rv = rv - rv.mean(0)
    return Spread(float(np.sqrt((c**2).sum(1).mean())), float(np.degrees(np.sqrt((rv**2).sum(1).mean()))))


def bootstrap_spread(
    pts2d: np.ndarray,
    pts3d: np.ndarray,
    pose: Pose,
    focal_px: float,
    width: int,
    height: int,
    *,
    samples: int,
    seed: int,
    pp_prior_frac: float = 0.05,
) -> Spread | None:
    """Spread of the pose re-solved on ``samples`` resamplings (with replacement) of the inliers.

    pts2d (N, 2) px and pts3d (N, 3) the pose's inlier correspondences; each resampling is solved by PnP with
    unknown focal (seeded) and refined like the pose itself (refine.py). None when fewer than two samples
    give a pose (or ``samples`` < 2).
    """
    pts2d, pts3d = np.asarray(pts2d, float), np.asarray(pts3d, float)
    n = len(pts2d)
    if samples < 2 or n < 6:
        return None
    rng = np.random.default_rng(seed)
    centres, rotations = [], []
    for b in range(samples):
        idx = rng.integers(0, n, n)
        found = pnp_unknown_focal(
            pts2d[idx], pts3d[idx], width, height, focal_px=focal_px, max_error_px=8.0, seed=seed + b, max_trials=200
        )
        start, f = found[:2] if found is not None else (pose, focal_px)
        ref = refine_pose_intrinsics(pts2d[idx], pts3d[idx], start, f, width, height, pp_prior_frac=pp_prior_frac)
        if not (np.isfinite(ref.pose.translation).all() and np.isfinite(ref.pose.rotation).all()):
            continue
        centres.append(ref.pose.centre)
        rotations.append(ref.pose.rotation)
    if len(centres) < 2:
        return None
    return rms_spread(np.array(centres), np.array(rotations), pose.rotation)


# --------------------------------------------------------------------------- the GPS alignment's own spread


def _gravity_fit(centres, rotations, targets, heights) -> Sim3:
    """The align stage's gravity fit (align.fit_gravity_sim3) on given inliers, without RANSAC."""
    up, _ = up_from_cameras(rotations)
    r_up = rotation_between(up, np.array([0.0, 0.0, 1.0]))
    levelled = centres @ r_up.T
    planar = umeyama(np.c_[levelled[:, :2], np.zeros(len(levelled))], np.c_[targets[:, :2], np.zeros(len(targets))])
    yaw = np.arctan2(planar.rotation[1, 0], planar.rotation[0, 0])
    r_yaw = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    tz = float(np.median(heights - planar.scale * levelled[:, 2]))
    return Sim3(planar.scale, r_yaw @ r_up, np.array([planar.translation[0], planar.translation[1], tz]))


def bootstrap_alignment(
    centres_model: np.ndarray,
    rotations_model: np.ndarray,
    targets_enu: np.ndarray,
    heights: np.ndarray,
    fitted: Sim3,
    *,
    samples: int = 64,
    seed: int = 0,
) -> list[Sim3]:
    """ENU'-from-ENU transforms: the gravity alignment re-fitted on resamplings of its GPS inliers, composed
    with the inverse of the fitted one (identity when the GPS agree perfectly).

    centres_model (N, 3), rotations_model (N, 3, 3) cam_from_world, targets_enu (N, 3) and heights (N,) (the
    ENU heights the vertical offset is fixed by) of the fit's inliers; ``fitted``: enu_from_model.
    """
    n = len(centres_model)
    if n < 3 or samples < 2:
        return []
    rng = np.random.default_rng(seed)
    inverse = fitted.inverse()
    out = []
    for _ in range(samples):
        idx = rng.integers(0, n, n)
        if len(np.unique(idx)) < 3:
            continue
        sim = _gravity_fit(centres_model[idx], rotations_model[idx], targets_enu[idx], heights[idx])
        out.append(Sim3(sim.scale * inverse.scale, sim.rotation @ inverse.rotation, sim.apply(inverse.translation)))
    return out


def alignment_spread(pose: Pose, deltas: list[Sim3]) -> Spread | None:
    """Spread of a cam_from_world pose (ENU) under the alignment's resampled transforms (None: none known)."""
    if len(deltas) < 2:
        return None
    moved = [d.transform_pose(pose) for d in deltas]
    return rms_spread(np.array([p.centre for p in moved]), np.array([p.rotation for p in moved]), pose.rotation)


def read_alignment_deltas(alignment: dict) -> list[Sim3]:
    """The resampled alignment transforms of ``alignment.json`` (empty for a non-metric or older alignment)."""
    if not alignment.get("metric"):
        return []
    return [Sim3.from_dict(d) for d in (alignment.get("bootstrap") or {}).get("deltas", [])]


# --------------------------------------------------------------------------- the calibrated σ


def combine(
    covariance: Spread, bootstrap: Spread | None, alignment: Spread | None, cfg: UncertaintyConfig
) -> tuple[float, float]:
    """(centre σ, rotation σ): inflation × sqrt(max(covariance, bootstrap)² + alignment²), per component."""

    def one(cov: float, boot: float | None, align: float | None, k: float) -> float:
        if not np.isfinite(cov):
            return float("inf")
        photo = max(cov, boot) if boot is not None and np.isfinite(boot) else cov
        frame = align if align is not None and np.isfinite(align) else 0.0
        return float(k * np.hypot(photo, frame))

    return (
        one(covariance.centre_m, bootstrap and bootstrap.centre_m, alignment and alignment.centre_m,
            cfg.centre_inflation),
        one(covariance.rotation_deg, bootstrap and bootstrap.rotation_deg, alignment and alignment.rotation_deg,
            cfg.rotation_inflation),
    )  # fmt: skip


def calibrated_sigma(
    pts2d: np.ndarray,
    pts3d: np.ndarray,
    pose: Pose,
    focal_px: float,
    width: int,
    height: int,
    cfg: UncertaintyConfig,
    *,
    covariance: tuple[float, float],
    alignment: list[Sim3] | None = None,
    pp_prior_frac: float = 0.05,
    seed: int | None = None,
) -> Sigma:
    """The calibrated σ of one pose.

    pts2d (N, 2) px, pts3d (N, 3) model frame: the pose's inlier correspondences; ``pose`` cam_from_world and
    ``focal_px`` the solution; ``covariance``: (centre σ, rotation σ °) of the solver's own covariance;
    ``alignment``: the align stage's resampled ENU transforms (:func:`read_alignment_deltas`; None or empty:
    no alignment term, e.g. a non-metric scene); ``seed``: the bootstrap's seed (default ``cfg.seed``).
    """
    cov = Spread(float(covariance[0]), float(covariance[1]))
    boot = bootstrap_spread(
        pts2d, pts3d, pose, focal_px, width, height, samples=cfg.bootstrap_samples,
        seed=cfg.seed if seed is None else seed, pp_prior_frac=pp_prior_frac,
    )  # fmt: skip
    return sigma_of(cov, boot, alignment_spread(pose, alignment or []), cfg)


def sigma_of(cov: Spread, boot: Spread | None, align: Spread | None, cfg: UncertaintyConfig) -> Sigma:
    """The calibrated σ from its terms (:func:`combine`): published (with the alignment) and within the model."""
    centre, rotation = combine(cov, boot, align, cfg)
    model_centre, model_rotation = combine(cov, boot, None, cfg)
    return Sigma(
        centre_m=centre, rotation_deg=rotation, model_centre_m=model_centre, model_rotation_deg=model_rotation,
        covariance=cov, bootstrap=boot, alignment=align,
    )  # fmt: skip
