"""Every number the evaluator compares against, in one place.

Change a threshold here and the evaluator, the summaries, the leaderboards and the docs tables follow.
Translation thresholds are in metres for metric scenes and in model units for non-metric scenes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

# Bump when a change would alter any number in a summary (metrics, thresholds, pooling, bootstrap).
EVALUATOR_VERSION = "1.1.0"  # 1.1: judged queries per threshold (σ), comparison tolerance


@dataclass(frozen=True, kw_only=True)
class Thresholds:
    """Recall thresholds and statistics settings of the standard evaluator."""

    # paper Table 4 (angular columns), degrees
    rotation_deg: tuple[float, ...] = (5.0, 15.0, 30.0, 45.0, 60.0, 90.0)
    # paper Table 4 (translation columns), metres (model units in a non-metric scene)
    translation_m: tuple[float, ...] = (0.5, 1.0, 2.5, 4.0, 5.0, 7.5, 10.0)
    # long-term localisation benchmarks (Aachen Day-Night, RobotCar Seasons): (metres, degrees), t AND R
    joint_m_deg: tuple[tuple[float, float], ...] = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))
    # bootstrap resamples for 95 % intervals: 2000 keeps the interval ends stable to ~1 query in 26
    bootstrap_samples: int = 2000
    # fixed seed so that a summary is reproducible bit for bit
    bootstrap_seed: int = 0
    # two-sided interval level
    confidence: float = 0.95
    # a rotation/translation counts as within a threshold when error <= threshold (inclusive)
    inclusive: bool = field(default=True)
    # relative tolerance of every threshold comparison: error <= t (1 + rel_tol) counts as within (exclusive:
    # error < t (1 - rel_tol)), so an error printed as exactly the threshold (1.0 m +- 3e-15) is within
    rel_tol: float = 1e-9
    # a query whose ground truth carries sigma is judged at a threshold only where threshold >= sigma_k * sigma
    # (translation thresholds vs sigma_center_m, angular vs sigma_rotation_deg, joint bins need both); 3 sigma
    # puts the truth's own error below the threshold for 99.7 % of Gaussian truths (docs/EVALUATION.md)
    sigma_k: float = 3.0
    # bootstrap resamples are drawn and reduced in chunks of about this many (resample, query) cells, so the
    # memory is bounded (~100 MB) whatever the number of queries
    bootstrap_chunk_cells: int = 4_000_000

    def to_dict(self) -> dict:
        return {
            "rotation_deg": list(self.rotation_deg),
            "translation": list(self.translation_m),
            "joint_translation_rotation": [list(p) for p in self.joint_m_deg],
            "comparison": (
                f"error <= threshold * (1 + {self.rel_tol:g})"
                if self.inclusive
                else f"error < threshold * (1 - {self.rel_tol:g})"
            ),
            "judging": {
                "sigma_k": self.sigma_k,
                "rule": (
                    f"a query is judged at a threshold only where threshold * (1 + {self.rel_tol:g}) >= "
                    f"{self.sigma_k:g} * sigma of its ground truth (translation: sigma_center_m, rotation: "
                    "sigma_rotation_deg, joint: both); a query without sigma is judged at every threshold"
                ),
            },
            "bootstrap": {
                "samples": self.bootstrap_samples,
                "seed": self.bootstrap_seed,
                "confidence": self.confidence,
                "method": "percentile, queries resampled with replacement (failures included)",
            },
        }


DEFAULT_THRESHOLDS = Thresholds()

# The largest |component| of a submitted tvec (scene units: metres, model units in a non-metric scene). A
# camera 10^6 km away is no pose of a scene; above this, squares and sums of errors could overflow to inf.
MAX_ABS_TRANSLATION = 1e9

# Validation tolerances for submitted rotations.
# A quaternion whose norm is off by more than this is rejected (not silently normalised): 1e-3 accepts
# values printed with 4+ decimals, rejects anything that was not meant as a unit quaternion.
QUAT_NORM_TOL = 1e-3
# max |R^T R - I| entry for a submitted rotation matrix: matrices printed with 4+ decimals pass.
ROTATION_ORTHO_TOL = 1e-3

# The largest predictions file read (bytes). 64 MiB holds ~400 000 queries with full precision and
# extras, far beyond any scene; bigger files are refused before parsing so memory stays bounded.
MAX_PREDICTIONS_BYTES = 64 * 1024 * 1024

# Convention guard: an alternative reading of the submitted poses is reported when its median rotation
# AND translation errors are both no worse than as submitted, and one of them is at most this fraction of
# the submitted one (and, for rotation, at least CONVENTION_MIN_GAIN_DEG better).
CONVENTION_RATIO = 0.5
CONVENTION_MIN_GAIN_DEG = 2.0
# ...and only with at least this many localised queries (fewer cannot support the claim)
CONVENTION_MIN_QUERIES = 3
