"""Learned local features for the register stage: ALIKED keypoints matched by LightGlue (kornia's models).

Option ``build.register.features = "aliked-lightglue"`` (docs/REGISTRATION.md §2.1). SIFT rarely survives the
change from an archival print to a street-level photo of today; a learned detector/descriptor with a learned
matcher finds hundreds of correct correspondences where SIFT finds a handful. The contemporary model's 3-D
points are SIFT tracks, so the learned matches are lifted to 3-D by triangulation instead:

1. every posed contemporary frame gets ALIKED features once (cached in ``registration/learned/``);
2. per historic photo, the ``learned.top_k`` frames with the most mutual nearest neighbours of its descriptors
   (one matrix product per frame) are matched with LightGlue and verified by a fundamental-matrix RANSAC;
3. a historic keypoint matched in two frames whose camera centres differ (different panoramas or positions) is
   triangulated from those frames' known poses (ENU metres), kept when the rays meet at ≥
   ``learned.min_angle_deg`` and reproject within ``verify_max_error_px`` in every frame that saw it;
4. the historic keypoints and their triangulated points go through the same PnP-RANSAC with unknown focal
   length, refinement and acceptance rule as the SIFT path (``pose_solve.solve_pose``).


Modules: :mod:`.weights` (where the checkpoints are, their installation), :mod:`.matcher` (ALIKED + LightGlue and
the features' cache), :mod:`.lift` (register side: 2-D/3-D correspondences of a historic photo),
:mod:`.database` (reconstruct side: learned matches of the contemporary frames as a COLMAP database).
"""

from histscene.build.learned.database import learned_database, match_contemporary, overlap_pairs
from histscene.build.learned.lift import ContemporaryFrames, correspondences, triangulate
from histscene.build.learned.matcher import (
    Features,
    LearnedMatcher,
    cached_features,
    features_tag,
    learned_pair_match,
    mutual_neighbours,
    verified_match,
)
from histscene.build.learned.weights import (
    LEARNED_FILES,
    WEIGHT_FILES,
    WEIGHTS_ENV,
    WHEEL_MEMBERS,
    fetch_weights,
    install_weights,
    weight_paths,
    weights_dir,
)

__all__ = [
    "LEARNED_FILES", "WEIGHTS_ENV", "WEIGHT_FILES", "WHEEL_MEMBERS", "ContemporaryFrames", "Features",
    "LearnedMatcher", "cached_features", "correspondences", "features_tag", "fetch_weights", "install_weights",
    "learned_database", "learned_pair_match", "match_contemporary", "mutual_neighbours", "overlap_pairs",
    "triangulate", "verified_match", "weight_paths", "weights_dir",
]  # fmt: skip
