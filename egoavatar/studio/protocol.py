"""How far a protocol's test motions are from its training motions: per test clip, the PA-MPJPE of each test pose
to its nearest training pose (the paper's supplementary reports 1.56–14.0 cm), computed from the motion library
alone (no capture needed)."""

from __future__ import annotations

import numpy as np
import torch

from egoavatar.bundle import AvatarBundle
from egoavatar.evaluation.metrics import nearest_pa_mpjpe
from egoavatar.studio.capture import sequence_motion
from egoavatar.studio.mocap import sequence_clips


def protocol_report(protocol: int = 2, subject: str = "s1", every: int = 2,
                    training: tuple[str, ...] = ("train_hmd", "train_nohmd")) -> dict:
    """Per test clip of ``protocol``: frames and the min / median / max nearest-training-pose PA-MPJPE (cm), the
    subject's keypoints at 25 fps, every ``every``-th pose of both sides."""
    char = AvatarBundle.open(subject).character()

    def keypoints(clips: list[str]) -> dict[str, np.ndarray]:
        out = {}
        for c in clips:
            theta = sequence_motion(char, [c])[0][::every]
            with torch.no_grad():
                out[c] = char.keypoints(torch.from_numpy(theta)).numpy()
        return out

    train_clips = list(dict.fromkeys(c for seq in training for c in sequence_clips(seq, protocol)))
    train = np.concatenate(list(keypoints(train_clips).values()))
    clips, all_d = {}, []
    for clip, kp in keypoints(sequence_clips("test_hmd", protocol)).items():
        d = np.asarray(nearest_pa_mpjpe(kp, train)) * 100
        all_d.append(d)
        clips[clip] = {"poses": len(kp), "min_cm": float(d.min()), "median_cm": float(np.median(d)),
                       "max_cm": float(d.max())}
    d = np.concatenate(all_d)
    return {"protocol": protocol, "subject": subject, "every": every, "training_poses": len(train),
            "training_clips": len(train_clips), "test_poses": len(d), "min_cm": float(d.min()),
            "median_cm": float(np.median(d)), "max_cm": float(d.max()), "clips": clips}
