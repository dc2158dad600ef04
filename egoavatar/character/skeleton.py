"""The 54-DoF skeleton and the 25 keypoints: one static table, the single source of truth.

World frame: metres, y up, the character faces +z in its rest pose, its left hand is at +x
(the SMPL convention). Each joint rotates about its rest head position; its DoFs are angles
about the axes of its *rest bone frame* (Blender convention of the anny rig: y runs along the
bone from head to tail, x is the main flexion axis, z the secondary one), applied in the listed
order (intrinsic). The root has a global translation (metres) and a global rotation given as a
rotation vector in world axes (radians). Limits are in degrees here and radians everywhere else.
``docs/SKELETON.md`` is generated from this table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DofSpec:
    name: str
    axis: str  # "x" | "y" | "z" (bone-frame rotation), "tx"/"ty"/"tz" (root translation), "rx"/"ry"/"rz" (root rotvec)
    min_deg: float
    max_deg: float
    meaning: str


@dataclass(frozen=True)
class JointSpec:
    name: str
    bones: tuple[str, ...]  # anny bones whose head this joint rotates about (several: their mean head)
    dofs: tuple[DofSpec, ...]


def _d(name: str, axis: str, lo: float, hi: float, meaning: str) -> DofSpec:
    return DofSpec(name, axis, lo, hi, meaning)


# Translation limits are in metres, stored in the *_deg fields for uniformity of the table.
_ROOT_T = 50.0
_ROT_FREE = 360.0


def _arm(side: str, s: str) -> tuple[JointSpec, ...]:
    """One arm; ``s`` is "L"/"R". Axes whose sign flips between sides get mirrored limits."""
    lo_hi = (lambda lo, hi: (lo, hi)) if s == "L" else (lambda lo, hi: (-hi, -lo))
    return (
        JointSpec(f"{side}_clavicle", (f"clavicle.{s}",), (
            _d(f"{side}_clavicle_x", "x", -15, 20, "clavicle protraction/retraction"),
            _d(f"{side}_clavicle_z", "z", *lo_hi(-10, 30), "clavicle elevation/depression"),
        )),
        JointSpec(f"{side}_shoulder", (f"upperarm01.{s}",), (
            _d(f"{side}_shoulder_x", "x", -70, 170, "shoulder flexion/extension"),
            _d(f"{side}_shoulder_z", "z", *lo_hi(-60, 135), "shoulder abduction/adduction (from the A-pose)"),
            _d(f"{side}_shoulder_y", "y", -95, 95, "upper-arm twist (humeral rotation)"),
        )),
        JointSpec(f"{side}_elbow", (f"lowerarm01.{s}",), (
            _d(f"{side}_elbow_x", "x", -5, 150, "elbow flexion (hinge)"),
        )),
        JointSpec(f"{side}_forearm", (f"lowerarm02.{s}",), (
            _d(f"{side}_forearm_y", "y", -90, 90, "forearm pronation/supination"),
        )),
        JointSpec(f"{side}_wrist", (f"wrist.{s}",), (
            # the anny hand bone's x axis lies along the palm normal: x deviates, z flexes
            _d(f"{side}_wrist_x", "x", -35, 35, "wrist radial/ulnar deviation"),
            _d(f"{side}_wrist_z", "z", -75, 75, "wrist flexion/extension"),
        )),
    )


def _leg(side: str, s: str) -> tuple[JointSpec, ...]:
    lo_hi = (lambda lo, hi: (lo, hi)) if s == "L" else (lambda lo, hi: (-hi, -lo))
    toes = tuple(f"toe{i}-1.{s}" for i in range(1, 6))
    return (
        JointSpec(f"{side}_hip", (f"upperleg01.{s}",), (
            _d(f"{side}_hip_x", "x", -125, 35, "hip flexion/extension"),
            _d(f"{side}_hip_z", "z", *lo_hi(-45, 30), "hip abduction/adduction"),
            _d(f"{side}_hip_y", "y", -45, 45, "thigh rotation"),
        )),
        JointSpec(f"{side}_knee", (f"lowerleg01.{s}",), (
            _d(f"{side}_knee_x", "x", -5, 150, "knee flexion (hinge)"),
        )),
        JointSpec(f"{side}_ankle", (f"foot.{s}",), (
            _d(f"{side}_ankle_x", "x", -25, 45, "ankle dorsi/plantarflexion"),
            _d(f"{side}_ankle_z", "z", -25, 25, "foot abduction/adduction"),
            _d(f"{side}_ankle_y", "y", -30, 30, "foot inversion/eversion"),
        )),
        JointSpec(f"{side}_toes", toes, (
            _d(f"{side}_toes_x", "x", -40, 60, "toe flexion/extension"),
        )),
    )


JOINTS: tuple[JointSpec, ...] = (
    JointSpec("root", ("root",), (
        _d("root_tx", "tx", -_ROOT_T, _ROOT_T, "global translation x (m)"),
        _d("root_ty", "ty", -_ROOT_T, _ROOT_T, "global translation y (m)"),
        _d("root_tz", "tz", -_ROOT_T, _ROOT_T, "global translation z (m)"),
        _d("root_rx", "rx", -_ROT_FREE, _ROT_FREE, "global rotation vector x"),
        _d("root_ry", "ry", -_ROT_FREE, _ROT_FREE, "global rotation vector y"),
        _d("root_rz", "rz", -_ROT_FREE, _ROT_FREE, "global rotation vector z"),
    )),
    JointSpec("spine_lower", ("spine04",), (
        _d("spine_lower_x", "x", -30, 30, "lumbar flexion/extension"),
        _d("spine_lower_z", "z", -20, 20, "lumbar lateral bend"),
        _d("spine_lower_y", "y", -15, 15, "lumbar twist"),
    )),
    JointSpec("spine_middle", ("spine03",), (
        _d("spine_middle_x", "x", -25, 30, "lower-thoracic flexion/extension"),
        _d("spine_middle_z", "z", -20, 20, "lower-thoracic lateral bend"),
        _d("spine_middle_y", "y", -25, 25, "lower-thoracic twist"),
    )),
    JointSpec("spine_upper", ("spine01",), (
        _d("spine_upper_x", "x", -20, 25, "upper-thoracic flexion/extension"),
        _d("spine_upper_z", "z", -15, 15, "upper-thoracic lateral bend"),
        _d("spine_upper_y", "y", -25, 25, "upper-thoracic twist"),
    )),
    JointSpec("neck", ("neck01",), (
        _d("neck_x", "x", -40, 50, "neck flexion/extension"),
        _d("neck_z", "z", -35, 35, "neck lateral bend"),
    )),
    JointSpec("head", ("head",), (
        _d("head_x", "x", -40, 40, "head nod"),
        _d("head_z", "z", -30, 30, "head tilt"),
        _d("head_y", "y", -75, 75, "head turn"),
    )),
    *_arm("left", "L"),
    *_arm("right", "R"),
    *_leg("left", "L"),
    *_leg("right", "R"),
)

DOFS: tuple[DofSpec, ...] = tuple(d for j in JOINTS for d in j.dofs)
DOF_NAMES: tuple[str, ...] = tuple(d.name for d in DOFS)
JOINT_NAMES: tuple[str, ...] = tuple(j.name for j in JOINTS)
NUM_DOF = len(DOFS)
NUM_JOINTS = len(JOINTS)
assert NUM_DOF == 54, NUM_DOF

ROOT_TRANSLATION = slice(0, 3)
ROOT_ROTATION = slice(3, 6)

_AXES = {"x": 0, "y": 1, "z": 2}


def dof_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """-> (dof_joint [54] int, dof_axis [54] int in 0..2, theta_min [54], theta_max [54] radians/metres)."""
    joint, axis, lo, hi = [], [], [], []
    for ji, j in enumerate(JOINTS):
        for d in j.dofs:
            joint.append(ji)
            axis.append(_AXES[d.axis[-1]])
            scale = 1.0 if d.axis.startswith("t") else math.pi / 180.0
            lo.append(d.min_deg * scale)
            hi.append(d.max_deg * scale)
    return (np.array(joint), np.array(axis), np.array(lo), np.array(hi))


def joint_dof_slots() -> np.ndarray:
    """-> [J, 3] index of each joint's bone-frame DoFs in θ in application order, -1 where unused.

    The root's slots are -1: its rotation vector and translation are handled apart."""
    slots = -np.ones((NUM_JOINTS, 3), dtype=np.int64)
    k = 0
    for ji, j in enumerate(JOINTS):
        for si in range(len(j.dofs)):
            if ji > 0:
                slots[ji, si] = k
            k += 1
    return slots


def joint_dof_axes() -> np.ndarray:
    """-> [J, 3] axis (0..2) of each slot of ``joint_dof_slots`` (0 where unused)."""
    axes = np.zeros((NUM_JOINTS, 3), dtype=np.int64)
    for ji, j in enumerate(JOINTS):
        if ji == 0:
            continue
        for si, d in enumerate(j.dofs):
            axes[ji, si] = _AXES[d.axis]
    return axes


@dataclass(frozen=True)
class KeypointSpec:
    name: str
    bone: str  # anny bone whose rest head is the keypoint


# The 15 body joints of mo2cap2 / EgoWholeMocap, then the five finger roots (MCP joints) per hand.
KEYPOINTS: tuple[KeypointSpec, ...] = (
    KeypointSpec("neck", "neck01"),
    KeypointSpec("right_shoulder", "upperarm01.R"),
    KeypointSpec("right_elbow", "lowerarm01.R"),
    KeypointSpec("right_wrist", "wrist.R"),
    KeypointSpec("left_shoulder", "upperarm01.L"),
    KeypointSpec("left_elbow", "lowerarm01.L"),
    KeypointSpec("left_wrist", "wrist.L"),
    KeypointSpec("right_hip", "upperleg01.R"),
    KeypointSpec("right_knee", "lowerleg01.R"),
    KeypointSpec("right_ankle", "foot.R"),
    KeypointSpec("right_toe", "toe1-2.R"),
    KeypointSpec("left_hip", "upperleg01.L"),
    KeypointSpec("left_knee", "lowerleg01.L"),
    KeypointSpec("left_ankle", "foot.L"),
    KeypointSpec("left_toe", "toe1-2.L"),
    *(KeypointSpec(f"right_{f}_root", b + ".R") for f, b in (
        ("thumb", "finger1-2"), ("index", "finger2-1"), ("middle", "finger3-1"),
        ("ring", "finger4-1"), ("little", "finger5-1"))),
    *(KeypointSpec(f"left_{f}_root", b + ".L") for f, b in (
        ("thumb", "finger1-2"), ("index", "finger2-1"), ("middle", "finger3-1"),
        ("ring", "finger4-1"), ("little", "finger5-1"))),
)
KEYPOINT_NAMES: tuple[str, ...] = tuple(k.name for k in KEYPOINTS)
NUM_KEYPOINTS = len(KEYPOINTS)
assert NUM_KEYPOINTS == 25


def _mirror(name: str) -> str:
    for a, b in (("left_", "right_"), ("right_", "left_")):
        if name.startswith(a):
            return b + name[len(a):]
    return name


# The joint groups of the per-joint diagnoses (benchmarks/pose_diagnosis.py, `egoavatar eval ik`): name -> indices.
_GROUP_KEYS = {"neck/head": ("neck", "head"), "shoulders": ("shoulder",), "elbows": ("elbow",),
               "wrists/hands": ("wrist", "_root"), "hips": ("hip",), "knees": ("knee",), "ankles/toes": ("ankle", "toe")}
KEYPOINT_GROUPS: dict[str, tuple[int, ...]] = {
    g: tuple(i for i, n in enumerate(KEYPOINT_NAMES) if any(k in n for k in keys)) for g, keys in _GROUP_KEYS.items()}
# the joints the down-facing camera sees worst (knees, ankles, toes): the motion prior's ``blend_legs``, the
# detector's ``--leg-weight``
LEG_JOINTS: tuple[int, ...] = KEYPOINT_GROUPS["knees"] + KEYPOINT_GROUPS["ankles/toes"]

# index of each keypoint's left/right counterpart (itself on the midline): a mirrored body's keypoints
KEYPOINT_MIRROR: tuple[int, ...] = tuple(KEYPOINT_NAMES.index(_mirror(n)) for n in KEYPOINT_NAMES)

# Body parts (per-vertex labels). The five ARAP parts of the EgoDeformer are head, hands and feet.
PARTS: tuple[str, ...] = (
    "torso", "head", "left_arm", "right_arm", "left_hand", "right_hand",
    "left_leg", "right_leg", "left_foot", "right_foot",
)
ARAP_PARTS: tuple[str, ...] = ("head", "left_hand", "right_hand", "left_foot", "right_foot")
JOINT_PART: dict[str, str] = {
    "root": "torso", "spine_lower": "torso", "spine_middle": "torso", "spine_upper": "torso",
    "neck": "head", "head": "head",
    **{f"{s}_{j}": f"{s}_arm" for s in ("left", "right") for j in ("clavicle", "shoulder", "elbow", "forearm")},
    **{f"{s}_wrist": f"{s}_hand" for s in ("left", "right")},
    **{f"{s}_{j}": f"{s}_leg" for s in ("left", "right") for j in ("hip", "knee")},
    **{f"{s}_{j}": f"{s}_foot" for s in ("left", "right") for j in ("ankle", "toes")},
}
