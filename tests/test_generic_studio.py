"""The generic studio's motions and people: new poses within the skeleton's limits, plans shards agree on."""

from __future__ import annotations

import numpy as np
import pytest

from egoavatar.character import skeleton as S
from egoavatar.errors import InvalidInputError
from egoavatar.studio.generic import (
    ARM_DOFS,
    FOOT_KEYPOINTS,
    LEG_DOFS,
    capture_generic,
    character_keypoints,
    ground_feet,
    perturb_motion,
    plan_people,
    window_motion,
)
from egoavatar.studio.mocap import sequence_clips

_J, _A, LO, HI = S.dof_tables()


def _motion(T: int, seed: int) -> np.ndarray:
    """A smooth in-limit motion [T, 54] (the root wanders freely)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, T)[:, None]
    mid, half = (LO + HI) / 2, (HI - LO) / 2
    theta = mid + 0.6 * half * np.sin(2 * np.pi * (t * rng.uniform(0.5, 2, S.NUM_DOF) + rng.uniform(0, 1, S.NUM_DOF)))
    theta[:, :6] = rng.normal(size=(T, 6)) * 0.1
    return theta.astype(np.float32)


def test_no_variety_no_swap_is_the_clip():
    theta = _motion(50, 0)
    out = perturb_motion(theta, [_motion(40, 1)], np.random.default_rng(0), variety=0.0, arm_swap=0.0)
    np.testing.assert_array_equal(out, theta)


def test_offsets_are_smooth_within_limits_and_leave_the_root():
    theta = _motion(250, 0)
    out = perturb_motion(theta, [], np.random.default_rng(3), variety=0.2)
    np.testing.assert_array_equal(out[:, :6], theta[:, :6])
    assert (out[:, 6:] >= LO[6:] - 1e-6).all() and (out[:, 6:] <= HI[6:] + 1e-6).all()
    offset = out[:, 6:] - theta[:, 6:]
    assert np.abs(offset).max() > 0.05  # it does move the joints (radians)
    # at most 0.4 Hz on ±0.2·range: per 25 fps frame the offset changes by far less than it spans
    assert np.abs(np.diff(offset, axis=0)).max() < 0.1 * np.abs(offset).max() + 1e-6


def test_a_clip_angle_beyond_a_limit_is_not_pulled_in():
    theta = _motion(30, 0)
    k = S.DOF_NAMES.index("left_knee_x")
    theta[:, k] = HI[k] + 0.2  # a retargeted clip slightly over the limit
    out = perturb_motion(theta, [], np.random.default_rng(1), variety=0.1)
    assert (out[:, k] <= theta[:, k] + 1e-6).all() and (out[:, k] >= LO[k]).all()


def test_arm_swap_takes_a_donor_arm_and_keeps_the_rest():
    theta, donor = _motion(60, 0), _motion(80, 1)
    out = perturb_motion(theta, [donor], np.random.default_rng(0), variety=0.0, arm_swap=1.0)
    arms = np.concatenate(list(ARM_DOFS.values()))
    rest = np.setdiff1d(np.arange(S.NUM_DOF), arms)
    np.testing.assert_array_equal(out[:, rest], theta[:, rest])
    for idx in ARM_DOFS.values():
        # the donor's arm, a contiguous (looped) stretch of it from some start frame
        start = int(np.argmin(np.abs(donor[:, idx] - out[0, idx]).sum(1)))
        np.testing.assert_array_equal(out[:, idx], donor[(start + np.arange(60)) % 80][:, idx])


def test_without_leg_swap_the_motions_are_those_of_earlier_sets():
    """leg_swap = 0 draws nothing more from the generator: the sets captured before it existed stay reproducible.
    The values are perturb_motion's before leg_swap existed (commit 7926dba), same inputs and seed."""
    theta, donor = _motion(60, 0), _motion(80, 1)
    out = perturb_motion(theta, [donor], np.random.default_rng(5), variety=0.1, arm_swap=0.5)
    np.testing.assert_allclose(out[[0, 30, 59]][:, [7, 20, 33, 50]], [
        [0.22057693, 0.04313698, -0.48380214, 0.541604],
        [-0.00714029, -0.13856979, -1.1709188, 0.5137146],
        [-0.19025834, 0.07840423, -0.16972649, 0.02406436]], rtol=0, atol=1e-6)


def test_leg_swap_takes_both_legs_from_one_donor_stretch():
    theta, donor = _motion(60, 0), _motion(80, 1)
    out = perturb_motion(theta, [donor], np.random.default_rng(0), variety=0.0, arm_swap=0.0, leg_swap=1.0)
    rest = np.setdiff1d(np.arange(S.NUM_DOF), LEG_DOFS)
    np.testing.assert_array_equal(out[:, rest], theta[:, rest])
    start = int(np.argmin(np.abs(donor[:, LEG_DOFS] - out[0, LEG_DOFS]).sum(1)))
    np.testing.assert_array_equal(out[:, LEG_DOFS], donor[(start + np.arange(60)) % 80][:, LEG_DOFS])


def test_ground_feet_puts_the_lowest_foot_point_where_the_clip_had_it(s1):
    """A swapped-in, bent pair of legs would float or sink; grounding restores the clip's foot height per frame."""
    keypoints = character_keypoints(s1)
    clip = np.zeros((4, S.NUM_DOF), np.float32)
    clip[:, 1] = [0.0, 0.05, 0.2, 0.0]  # standing, a little up, a jump, standing
    legs = clip.copy()
    for side in ("left", "right"):
        legs[:, S.DOF_NAMES.index(f"{side}_hip_x")] = np.deg2rad(-60)  # thighs forward
        legs[:, S.DOF_NAMES.index(f"{side}_knee_x")] = np.deg2rad(90)  # shins back: a sit without a chair
    low = lambda th: keypoints(th)[:, FOOT_KEYPOINTS, 1].min(axis=1)  # noqa: E731
    assert np.abs(low(legs) - low(clip)).min() > 0.05  # the bent legs lift the feet: the case to fix
    grounded = ground_feet(keypoints, legs, clip)
    np.testing.assert_allclose(low(grounded), low(clip), atol=1e-5)
    np.testing.assert_array_equal(np.delete(grounded, 1, axis=1), np.delete(legs, 1, axis=1))  # only root_ty moves
    with pytest.raises(InvalidInputError, match="differ"):
        ground_feet(keypoints, legs[:3], clip)


def test_a_motion_window_keeps_the_clip_spans_that_overlap_it():
    theta = _motion(100, 0)
    spans = [{"clip": "a", "start": 0, "frames": 40}, {"clip": "b", "start": 45, "frames": 30},
             {"clip": "c", "start": 80, "frames": 20}]
    out, cut = window_motion(theta, spans, 30, 40)  # frames 30..69: the end of a, all the blend, most of b
    np.testing.assert_array_equal(out, theta[30:70])
    assert cut == [{"clip": "a", "start": 0, "frames": 10}, {"clip": "b", "start": 15, "frames": 25}]
    tail, last = window_motion(theta, spans, 90, 40)  # clipped at the motion's end
    assert len(tail) == 10 and last == [{"clip": "c", "start": 0, "frames": 10}]
    for start, length in ((100, 5), (-1, 5), (0, 0)):
        with pytest.raises(InvalidInputError, match="window"):
            window_motion(theta, spans, start, length)


def test_perturbation_is_seeded():
    theta, donor = _motion(40, 0), _motion(40, 1)
    a = perturb_motion(theta, [donor], np.random.default_rng(7), variety=0.1)
    b = perturb_motion(theta, [donor], np.random.default_rng(7), variety=0.1)
    c = perturb_motion(theta, [donor], np.random.default_rng(8), variety=0.1)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_plans_do_not_depend_on_how_many_people_or_which_shard():
    """Person i is the same whether 5 or 9 people are asked for: a resumed, grown or sharded run agrees."""
    short, long = plan_people(5, seed=2), plan_people(9, seed=2)
    for a, b in zip(short, long, strict=False):
        assert (a.subject, a.clips, a.donor_clips, a.look, a.lighting, a.capture_seed) == \
               (b.subject, b.clips, b.donor_clips, b.look, b.lighting, b.capture_seed)
        assert a.motion_rng == b.motion_rng
    pool = set(sequence_clips("generic"))
    for p in long:
        assert set(p.clips) <= pool and set(p.donor_clips) <= pool and not set(p.clips) & set(p.donor_clips)
    assert len({p.capture_seed for p in long}) == len(long)
    assert plan_people(5, seed=3)[0].subject != short[0].subject


@pytest.mark.parametrize("shard", [(2, 2), (-1, 2), (0, 0)])
def test_a_bad_shard_is_a_clear_error(tmp_path, shard):
    with pytest.raises(InvalidInputError, match="shard"):
        capture_generic(tmp_path / "g", 2, 4, shard=shard)
