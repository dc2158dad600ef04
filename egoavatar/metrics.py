"""The metrics live in ``egoavatar.evaluation.metrics``; re-exported here for ``training.pose_detector``."""

from egoavatar.evaluation.metrics import mpjpe, nearest_pa_mpjpe, pa_mpjpe  # noqa: F401
