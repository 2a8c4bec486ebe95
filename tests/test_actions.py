"""The geometric action checks on motions made in the test.

Real clips: test_prepare_bandai_namco.
"""

import numpy as np
import pytest

from dcmotion.evaluation.actions import ACTIONS, describe, does_action, swings
from tests.conftest import synthetic_motion


def test_swings_count_reversals_larger_than_the_minimum_only():
    t = np.linspace(0, 4 * np.pi, 200)
    # up to 0.1, down to -0.1, up to 0.1, down to 0: four reversals of at least 0.05
    assert swings(0.1 * np.sin(t), 0.05) == 4
    assert swings(0.01 * np.sin(t), 0.05) == 0  # wiggles below the minimum
    assert swings(np.linspace(0, 1, 50), 0.05) == 0  # one way only
    assert swings(np.array([0.0]), 0.05) == 0


def test_a_walk_forward_is_a_walk_and_not_a_turn_or_a_bow():
    # the rest pose carried along its path (amplitude 0): it faces the way it moves
    joints = synthetic_motion("t2m", frames=120, seed=0, turn_degrees=0, amplitude=0.0)
    d = describe(joints)
    assert d.forward > 0 and abs(d.turn) < 45
    # a turning walk of the same kind turns the way it was made
    turning = describe(synthetic_motion("t2m", frames=120, seed=0, turn_degrees=90, amplitude=0.0))
    assert turning.turn == pytest.approx(90.0, abs=2.0)
    assert not ACTIONS["bow"].check(d)


def test_a_raised_right_wrist_is_seen_and_the_sides_are_not_mixed():
    joints = synthetic_motion("t2m", frames=60, seed=1, turn_degrees=0, amplitude=0.0).copy()
    joints -= joints[:, :1] * np.array([1.0, 0.0, 1.0])  # stand in place
    right_wrist, right_shoulder = 21, 17
    joints[30:, right_wrist] = joints[30:, right_shoulder] + np.array([0.0, 0.4, 0.0])
    d = describe(joints)
    assert d.wrist_over_shoulder[1] >= 0.35 and d.wrist_over_shoulder[0] < 0
    assert does_action("raise-up-right-hand", joints)
    assert not does_action("raise-up-left-hand", joints)
    assert not does_action("wave-right-hand", joints)  # raised, not swinging


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="unknown action"):
        does_action("fly", np.zeros((10, 22, 3)))
    with pytest.raises(ValueError, match=r"\(T >= 2, 22, 3\)"):
        describe(np.zeros((10, 21, 3)))
    bad = np.zeros((10, 22, 3))
    bad[3, 4, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        describe(bad)
