"""Geometric verification of loop candidates: GICP registration with its acceptance rules
(:mod:`.registration`), the verifier that keeps the keyframe clouds (:mod:`.verifier`), the
worker process the live node runs it in (:mod:`.worker`) and the keyframe cloud store
(:mod:`.cloud_store`). ``relative_yaw`` and ``refine`` are the contract's entry points."""

from mptf_ros.verification.registration import REASONS, PreparedCloud, VerificationError, VerificationResult
from mptf_ros.verification.verifier import Verifier, refine, relative_yaw

__all__ = ["Verifier", "VerificationError", "VerificationResult", "PreparedCloud", "REASONS", "relative_yaw", "refine"]
