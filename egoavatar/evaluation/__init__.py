"""Every evaluation on the studio benchmark (``egoavatar eval …``), beside the pipeline, on the paper's models:

- ``metrics``: MPJPE, PA-MPJPE, masked PSNR / SSIM (pure functions);
- ``detections``: the bundle's detector over a capture (cached) and the streaming IK on it: the pipeline's motion;
- ``ik``: the IKSolver with and without the MotionPrior and E_Reg (``eval ik``);
- ``geometry``: point-to-surface distance, P2SD and ego IoU of LBS / MotionDeformer / EgoDeformer (``eval geometry``);
- ``paper``: the paper's Tables 1-3 composed from them (``eval paper``, ``eval appearance``).

The detector's own evaluation (``eval pose``) is ``egoavatar.evaluation.pose.eval_pose``.
"""

from egoavatar.evaluation.paper import ROWS, appearance, appearance_report, markdown, orderings, paper_tables

__all__ = ["ROWS", "appearance", "appearance_report", "markdown", "orderings", "paper_tables"]
