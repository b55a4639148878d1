"""The PyBullet world, scenes, people and robot kinematics."""

import numpy as np
import pytest

from comatrack.sim.generate import SCENE_SEED_BASE, SCENES_PER_SPLIT
from comatrack.sim.paths import plan_path
from comatrack.sim.people import PERSON_RADIUS, Appearance
from comatrack.sim.robot import RobotBase
from comatrack.sim.scene import SceneParams, generate_scene
from comatrack.sim.tracking import OPPONENT, TRACKER, SimConfig, TrackingSim
from comatrack.sim.world import World


def test_two_worlds_are_independent():
    a, b = World(), World()
    try:
        a.build_scene(generate_scene(1))
        b.build_scene(generate_scene(2))
        a.add_person("p", Appearance("red", "black"), 0)
        b.add_person("p", Appearance("blue", "white"), 0)
        a.set_pose("p", 1.0, 2.0, 0.5)
        b.set_pose("p", 3.0, 1.0, -0.5)
        assert np.allclose(a.pose("p"), [1.0, 2.0, 0.5])
        assert np.allclose(b.pose("p"), [3.0, 1.0, -0.5])
        assert a.client._client != b.client._client
    finally:
        a.close()
        b.close()


def test_bodies_by_name_and_state_round_trip():
    world = World()
    world.build_scene(generate_scene(5))
    world.add_robot("tracker", (1, 1, 1), 0)
    with pytest.raises(ValueError, match="already exists"):
        world.add_robot("tracker", (1, 1, 1), 0)
    world.set_pose("tracker", 1.0, 1.0, 0.0)
    state = world.save_state()
    world.set_pose("tracker", 2.0, 3.0, 1.0)
    world.restore_state(state)
    assert np.allclose(world.pose("tracker"), [1.0, 1.0, 0.0])
    world.close()


def test_scene_is_a_function_of_its_seed_and_connected():
    a, b = generate_scene(42), generate_scene(42)
    assert np.array_equal(a.occupancy, b.occupancy) and a.blocks == b.blocks
    assert not np.array_equal(generate_scene(43).occupancy, a.occupancy) or generate_scene(43).size != a.size
    free = a.free_mask(PERSON_RADIUS + 0.05)
    cells = np.argwhere(free)
    rng = np.random.default_rng(0)
    for _ in range(5):  # any two free points are joined by a path (doorways connect every room)
        p, q = (a.cell_center(*cells[rng.integers(len(cells))]) for _ in range(2))
        assert plan_path(a, p, q, PERSON_RADIUS + 0.05, free=free) is not None


def test_split_scene_seeds_are_disjoint():
    ranges = [range(SCENE_SEED_BASE[s], SCENE_SEED_BASE[s] + SCENES_PER_SPLIT[s]) for s in ("train", "val", "test")]
    for i in range(3):
        for j in range(i + 1, 3):
            assert max(ranges[i].start, ranges[j].start) >= min(ranges[i].stop, ranges[j].stop)


def test_scene_params_validate():
    with pytest.raises(ValueError, match="door_width"):
        SceneParams(door_width=(0.5, 0.6))
    with pytest.raises(ValueError, match="rooms_x"):
        SceneParams(rooms_x=(3, 2))


def test_robot_never_passes_through_a_wall_and_reports_contact():
    scene = generate_scene(7)
    wall = next(b for b in scene.blocks if b.kind == "wall" and b.half_extents[1] > 1.0)  # a vertical wall
    x = wall.center[0] - wall.half_extents[0] - 0.5
    robot = RobotBase("r", np.array([x, wall.center[1], 0.0]))

    def contact(xy):
        return "wall" if scene.clearance_at(xy) < robot.radius else None

    contacts = set()
    for _ in range(40):
        contacts |= robot.step(np.array([1.0, 0.0, 0.0]), 0.1, 4, contact)
    assert "wall" in contacts
    assert robot.pose[0] < wall.center[0]
    assert scene.clearance_at(robot.pose[:2]) >= robot.radius - 1e-6


def test_robot_respects_speed_and_acceleration_limits():
    robot = RobotBase("r", np.zeros(3))
    robot.step(np.array([5.0, -5.0, 5.0]), 0.1, 4, lambda xy: None)  # out of range: clipped
    assert np.allclose(robot.velocity, [0.4, -0.4, 0.8])  # MAX_ACCEL * dt
    for _ in range(20):
        robot.step(np.array([1.0, -1.0, 1.0]), 0.1, 4, lambda xy: None)
    assert np.allclose(robot.velocity, [2.0, -1.0, 2.0])


def test_people_and_robots_stay_out_of_walls_and_contacts_are_reported(dt_episode):
    sim = TrackingSim(SimConfig(sensors="none", metric_source="analytic"))
    sim.load(dt_episode, seed=0)
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(150):
        sim.step({TRACKER: rng.uniform(-1, 1, 3)})
        seen |= sim.contacts[TRACKER]
        for walker in sim.walkers:
            assert sim.scene.clearance_at(walker.position) > walker.radius - 1e-6
        assert sim.scene.clearance_at(sim.robots[TRACKER].pose[:2]) >= sim.robots[TRACKER].radius - 1e-6
        for walker in sim.walkers:
            assert np.hypot(*(walker.position - sim.robots[TRACKER].pose[:2])) >= walker.radius + 0.3 - 1e-6
    assert seen & {"wall", "furniture", "person"}, "a random walk of 15 s should bump into something"
    sim.close()


def test_robot_robot_contact_is_reported(duel_episode):
    sim = TrackingSim(SimConfig(sensors="none", metric_source="analytic"))
    sim.load(duel_episode, seed=0)
    tracker, opponent = sim.robots[TRACKER].pose, sim.robots[OPPONENT].pose
    heading = np.arctan2(opponent[1] - tracker[1], opponent[0] - tracker[0]) - tracker[2]
    toward = np.array([np.cos(heading), np.sin(heading) / 2, 0.0])  # body-frame direction, normalised speeds
    hit = False
    for _ in range(30):
        sim.step({TRACKER: toward, OPPONENT: np.zeros(3)})
        hit = hit or "robot" in sim.contacts[TRACKER]
    assert hit and sim.step_record().robot_contact in (True, False)
    gap = np.hypot(*(sim.robots[TRACKER].pose[:2] - sim.robots[OPPONENT].pose[:2]))
    assert gap >= 0.6 - 1e-6
    sim.close()
