"""``benchmarks/lock_ceiling.py``'s account of where a lock left the true target."""

import importlib.util
import sys
from pathlib import Path

import numpy as np

spec = importlib.util.spec_from_file_location("lock_ceiling",
                                              Path(__file__).parents[1] / "benchmarks" / "lock_ceiling.py")
lock_ceiling = importlib.util.module_from_spec(spec)
sys.modules[spec.name] = lock_ceiling  # its dataclasses look their module up
spec.loader.exec_module(lock_ceiling)
LockStep, first_slip = lock_ceiling.LockStep, lock_ceiling.first_slip


def on_target(n):
    return [LockStep(lock=0, error=0.1, lock_unseen=0, target_track=0, target_unseen=0, target_age=9)] * n


def test_a_lock_that_stays_on_target_or_strays_briefly_never_slips():
    assert first_slip(on_target(50)) is None
    stray = LockStep(lock=0, error=1.5, lock_unseen=0, target_track=3, target_unseen=0, target_age=2)
    brief = [stray] * (lock_ceiling.SLIP_STEPS - 1)
    assert first_slip(on_target(10) + brief + on_target(10)) is None


def test_a_coasting_lock_whose_target_went_to_another_track_is_told_apart():
    drift = [LockStep(lock=0, error=1.2 + 0.1 * k, lock_unseen=4 + k, target_track=7, target_unseen=0, target_age=3 + k)
             for k in range(8)]
    assert first_slip(on_target(20) + drift) == \
        "step 20: lock 0 coasting (4 steps unmatched), 1.20 m off; target on track 7 (3 steps old, 0 unmatched)"


def test_a_lock_fed_by_someone_else_and_a_missing_lock_are_named():
    stolen = [LockStep(lock=2, error=1.5, lock_unseen=0, target_track=None, target_unseen=None, target_age=None)] * 6
    assert first_slip(on_target(3) + stolen) == "step 3: lock 2 took another detection, 1.50 m off; target not tracked"
    empty = [LockStep(lock=None, error=float("nan"), lock_unseen=None, target_track=5, target_unseen=2,
                      target_age=12)] * 6
    assert first_slip(empty) == "step 0: no lock; target on track 5 (12 steps old, 2 unmatched)"


def test_people_in_the_way_are_those_beside_the_line_between_robot_and_target():
    robot, target = np.array([0.0, 0.0]), np.array([2.0, 0.0])
    others = np.array([[1.0, 0.2], [1.0, 0.5], [2.3, 0.0], [-0.2, 0.1], [1.9, -0.3]])
    # in the way / too far beside the line / behind the target / behind the robot / in the way
    assert lock_ceiling.people_in_the_way(robot, target, others) == 2
    assert lock_ceiling.people_in_the_way(robot, target, np.zeros((0, 2))) == 0
