"""Splitting one box over two touching people with the lidar (comatrack.perception.bodies)."""

from __future__ import annotations

import numpy as np
import pytest

from comatrack.contract import Detection
from comatrack.perception.bodies import BodySplitter, locate_bodies
from comatrack.perception.common import clean_lidar
from comatrack.perception.projection import LidarRefiner, cylinder_box, locate
from comatrack.perception.synthetic import SyntheticPerson, SyntheticScene, lidar_scan, make_cameras, render

ANGLES = np.linspace(-np.pi, np.pi, 120, endpoint=False)  # 3 degrees apart, as the env's lidar
MIDDLE = 60  # the ray at bearing 0


def test_the_scan_is_cut_into_bodies_at_range_steps_and_twice_a_body_wide() -> None:
    ranges = np.full(120, 8.0)  # the room
    ranges[MIDDLE:MIDDLE + 3] = 2.2  # a person ...
    ranges[MIDDLE + 3:MIDDLE + 5] = 2.45  # ... and one stepping out from behind, 0.25 m farther
    ranges[MIDDLE + 20:MIDDLE + 26] = 2.0  # two side by side: one run 0.52 m end to end
    ranges[MIDDLE - 30:MIDDLE - 14] = 3.0  # a 2.4 m wall: never a body
    bodies = BodySplitter().bodies(ranges, ANGLES, ranges < 7.9)
    assert sorted(sorted(rays.tolist()) for rays in bodies.rays) == [
        list(range(MIDDLE, MIDDLE + 3)), list(range(MIDDLE + 3, MIDDLE + 5)),
        list(range(MIDDLE + 20, MIDDLE + 23)), list(range(MIDDLE + 23, MIDDLE + 26))]
    for index, rays in enumerate(bodies.rays):  # each ray knows its body
        assert np.all(bodies.body_of[rays] == index)
    assert np.sum(bodies.body_of >= 0) == 11
    wider = BodySplitter(split_width=0.6).bodies(ranges, ANGLES, ranges < 7.9)
    assert sorted(len(rays) for rays in wider.rays) == [2, 3, 6]  # 0.52 m is one body if a body may be 0.6 m


def _pair() -> tuple[SyntheticScene, np.ndarray, np.ndarray]:
    """The target at 2.4 m ahead and a look-alike touching it (0.43 m apart), half behind it."""
    target, clone = np.array([2.4, 0.0]), np.array([2.6, 0.38])
    scene = SyntheticScene(people=(SyntheticPerson(*target), SyntheticPerson(*clone)))
    return scene, target, clone


def test_a_box_between_two_touching_people_gives_one_point_on_each() -> None:
    scene, target, clone = _pair()
    camera = make_cameras()["front"]
    ranges, angles = lidar_scan(scene, n_rays=120)
    lidar = (ranges, angles, ranges < 9.9)
    refiner, splitter = LidarRefiner(body_radius=0.2), BodySplitter()
    bodies = splitter.bodies(*lidar)
    straddling = cylinder_box(camera, 0.5 * (target + clone), 0.2, 0.0, 1.75)  # the box a CNN gives there
    one, _, refined = locate(camera, straddling, lidar, refiner)
    assert refined and min(np.linalg.norm(one - target), np.linalg.norm(one - clone)) > 0.12  # between them
    found = locate_bodies(camera, straddling, lidar, refiner, splitter, bodies)
    assert [split for *_, split in found] == [True, True]
    (target_box, target_xy, *_), (clone_box, clone_xy, *_) = sorted(found, key=lambda part: part[1][1])
    assert np.linalg.norm(target_xy - target) < 0.1 and np.linalg.norm(clone_xy - clone) < 0.1
    # each body gets the columns of its own silhouette (the clone is to the left: smaller u) and the rows
    # of the box it came from
    for part_box, person in ((target_box, target), (clone_box, clone)):
        truth = cylinder_box(camera, person, 0.2, 0.0, 1.75)
        np.testing.assert_allclose(part_box[[0, 2]], truth[[0, 2]], atol=1.5)
        np.testing.assert_array_equal(part_box[[1, 3]], straddling[[1, 3]])
    assert clone_box[0] < target_box[0]
    # a box on the target alone keeps the refiner's point; without a splitter every box does
    alone = cylinder_box(camera, target, 0.2, 0.0, 1.75)
    for box, used in ((alone, splitter), (straddling, None)):
        (part_box, xy, cov, refined, split), = locate_bodies(camera, box, lidar, refiner, used, bodies)
        expected = locate(camera, box, lidar, refiner)
        assert not split and refined == expected[2] and part_box is box
        np.testing.assert_array_equal(xy, expected[0])
        np.testing.assert_array_equal(cov, expected[1])


def test_depth_lets_a_box_split_off_someone_farther_behind() -> None:
    """A look-alike 0.5 m behind the target and beside it: the refiner's surface (0.4 m deep) strikes only
    the target, so the box splits only when ``depth`` reaches the second body's returns."""
    target, behind = np.array([2.4, 0.0]), np.array([2.9, 0.3])
    scene = SyntheticScene(people=(SyntheticPerson(*target), SyntheticPerson(*behind)))
    camera = make_cameras()["front"]
    ranges, angles = lidar_scan(scene, n_rays=120)
    lidar = (ranges, angles, ranges < 9.9)
    refiner = LidarRefiner(body_radius=0.2)
    box = cylinder_box(camera, 0.5 * (target + behind), 0.2, 0.0, 1.75)
    for depth, expected in ((0.0, [target]), (0.8, [target, behind])):
        splitter = BodySplitter(depth=depth)
        found = locate_bodies(camera, box, lidar, refiner, splitter, splitter.bodies(*lidar))
        assert len(found) == len(expected)
        points = sorted((xy for _, xy, *_ in found), key=lambda xy: xy[1])
        for xy, person in zip(points, expected):
            assert np.linalg.norm(xy - person) < 0.12


def test_two_detections_of_one_body_in_a_view_keep_the_higher_score() -> None:
    def det(x: float, score: float, label: str = "person", split: bool = False) -> Detection:
        return Detection("front", np.zeros(4), score, label, floor_xy=np.array([x, 0.0]),
                         floor_cov=np.eye(2) * 0.01, extra={"split": split})

    kept = BodySplitter().drop_duplicates([det(2.1, 0.5, split=True), det(2.0, 0.9), det(2.5, 0.4),
                                           det(2.05, 0.3, label="robot")])
    assert [(d.floor_xy[0], d.label) for d in kept] == [(2.0, "person"), (2.5, "person"), (2.05, "robot")]


@pytest.mark.parametrize("param,value", [("jump", 0.0), ("split_width", -1.0), ("structure_width", 0.3),
                                         ("reach", 0.0), ("duplicate_distance", -0.1), ("depth", -0.5)])
def test_invalid_splitter_parameters_raise_naming_the_parameter(param: str, value: float) -> None:
    with pytest.raises(ValueError, match=param):
        BodySplitter(**{param: value})


def test_people_apart_are_detected_as_without_splitting() -> None:
    pytest.importorskip("torch")
    from comatrack.perception.learned import DEFAULT_CHECKPOINT, CNNDetector
    if not DEFAULT_CHECKPOINT.exists():
        pytest.skip("no trained perception checkpoint")
    scene = SyntheticScene(people=(SyntheticPerson(2.5, 0.0), SyntheticPerson(3.0, 1.5, shirt="green"),
                                   SyntheticPerson(-2.0, 0.5, shirt="blue")))
    obs = render(scene)
    plain, split = CNNDetector(split_bodies=False).detect(obs), CNNDetector().detect(obs)
    assert len(plain) == len(split) and not any(d.extra.get("split") for d in split)
    for a, b in zip(plain, split):
        np.testing.assert_allclose(a.floor_xy, b.floor_xy)
    assert clean_lidar(obs)[2].any()
