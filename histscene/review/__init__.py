"""Pose validation and review: diagnostics, overlays, the review page, the decisions file and Table 3.

``accepted_ids(layout)`` is what the split stage reads: the accepted historic ids, or None without decisions.
"""

from histscene.review.decisions import accepted_ids

__all__ = ["accepted_ids"]
