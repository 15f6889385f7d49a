"""Place-recognition evaluation: metrics, protocol ground truth, the evaluation pipeline and
its plots."""

from __future__ import annotations

from mptf_ros.evaluation.metrics import PRCurve, max_f1, pr_auc, pr_curve, recall_at_n, recall_curve, summary
from mptf_ros.evaluation.route_drive import HEADING_CATEGORIES, grade_closures

__all__ = ["PRCurve", "max_f1", "pr_auc", "pr_curve", "recall_at_n", "recall_curve", "summary", "grade_closures",
           "HEADING_CATEGORIES"]
