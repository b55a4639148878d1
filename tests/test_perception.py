"""Perception stages on synthetic scenes: geometry, oracle and classical detectors, HSV re-ID, keywords."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from comatrack import registry
from comatrack.contract import Detection, Detector, Embedder, Grounder
from comatrack.perception import (ClassicalDetector, HSVEmbedder, KeywordGrounder, OracleDetector,
                                  PerceptionInputError, box_floor_point, floor_point, fuse_views,
                                  parse_instruction)
from comatrack.perception.classical import _ViewCues, cluster_scan
from comatrack.perception.common import box_iou, clean_lidar
from comatrack.perception.oracle import mask_boxes
from comatrack.perception.projection import LidarRefiner, box_bearings, cylinder_box
from comatrack.perception.synthetic import (SyntheticPerson, SyntheticRobot, SyntheticScene, make_cameras,
                                            random_scene, render)

CAMERAS = make_cameras()


def _scene(*people: SyntheticPerson, robots: tuple[SyntheticRobot, ...] = (), instruction: str = "") -> SyntheticScene:
    return SyntheticScene(people=tuple(people), robots=robots, instruction=instruction)


# --- geometry -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("view", ["front", "left", "rear", "right"])
def test_floor_point_round_trips_through_camera_model(view: str) -> None:
    camera = CAMERAS[view]
    yaw = {"front": 0.0, "left": np.pi / 2, "rear": np.pi, "right": -np.pi / 2}[view]
    rng = np.random.default_rng(3)
    for _ in range(20):
        r, a = rng.uniform(1.5, 8.0), yaw + rng.uniform(-0.6, 0.6)
        point = np.array([r * np.cos(a), r * np.sin(a), 0.0])
        uv, depth = camera.project(point)
        assert depth[0] > 0
        assert 0 <= uv[0, 0] < camera.width and camera.height / 2 < uv[0, 1] < camera.height
        back = floor_point(camera, uv[0])
        np.testing.assert_allclose(back, point[:2], atol=1e-9)


def test_pixel_rays_follow_each_cameras_own_intrinsics() -> None:
    # the inverse intrinsics are cached by value: a camera with other intrinsics must not get stale rays
    camera = CAMERAS["front"]
    zoomed = dataclasses.replace(camera, intrinsics=camera.intrinsics * np.array([[2.0], [2.0], [1.0]]))
    pixels = np.random.default_rng(0).uniform([0, 0], [camera.width, camera.height], (50, 2))
    for cam in (camera, zoomed, camera):
        homogeneous = np.column_stack([pixels, np.ones(len(pixels))])
        rays = homogeneous @ np.linalg.inv(cam.intrinsics).T @ cam.extrinsics[:3, :3].T
        np.testing.assert_array_equal(cam.pixel_rays(pixels), rays / np.linalg.norm(rays, axis=1, keepdims=True))
    assert not np.allclose(camera.pixel_rays(pixels), zoomed.pixel_rays(pixels))


def test_pixel_above_horizon_has_no_floor_point() -> None:
    camera = CAMERAS["front"]
    assert floor_point(camera, np.array([64.0, 10.0])) is None


def test_box_floor_point_uses_head_when_feet_are_hidden() -> None:
    camera = CAMERAS["front"]
    head = camera.project(np.array([3.0, 0.0, 1.75]))[0][0]
    box = np.array([head[0] - 5, head[1], head[0] + 5, 55.0])  # bottom at the occluder's top edge
    xy, cov = box_floor_point(camera, box, bottom_visible=False)
    np.testing.assert_allclose(xy, [3.0, 0.0], atol=1e-6)
    assert cov.shape == (2, 2) and np.all(np.linalg.eigvalsh(cov) > 0)
    naive, _ = box_floor_point(camera, box)
    assert naive[0] > 4.5  # the bottom edge alone would put it far away


def test_floor_covariance_grows_with_distance() -> None:
    camera = CAMERAS["front"]
    spreads = []
    for r in (2.0, 6.0):
        box = cylinder_box(camera, np.array([r, 0.0]), 0.25, 0.0, 1.75)
        spreads.append(np.trace(box_floor_point(camera, box)[1]))
    assert spreads[1] > 4 * spreads[0]


def test_lidar_refiner_snaps_range_to_the_lidar_hit() -> None:
    angles = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    ranges = np.full(360, 10.0)
    hit = np.abs(angles - 0.2) < 0.04
    ranges[hit] = 4.0
    refiner = LidarRefiner(body_radius=0.2)
    guess = 4.8 * np.array([np.cos(0.2), np.sin(0.2)])
    xy, cov, refined = refiner.refine(guess, np.eye(2) * 0.3, (0.2, 0.05), ranges, angles, ranges < 9.9)
    assert refined
    assert abs(np.linalg.norm(xy) - 4.2) < 0.02
    assert abs(np.arctan2(xy[1], xy[0]) - 0.2) < 0.01
    assert np.trace(cov) < 0.3
    _, _, refined = refiner.refine(guess, np.eye(2) * 0.01, (-1.0, 0.05), ranges, angles, ranges < 9.9)
    assert not refined  # no lidar support in that bearing


def test_lidar_refiner_takes_the_surface_that_agrees_with_the_image() -> None:
    """Of two surfaces inside the box's bearing, the refiner takes the person's: not a nearer corner at the
    box's edge that a confident image estimate contradicts (beside the person, AT val episode 7), nor a
    wall behind the person; alone, either surface is taken."""
    angles = np.linspace(-np.pi, np.pi, 120, endpoint=False)  # 3 degrees apart, as the env's lidar
    person = np.abs(angles) < 0.06
    edge = int(np.argmin(np.abs(angles + 0.105)))
    refiner = LidarRefiner(body_radius=0.2)

    def refined_range(other: float | None, with_person: bool = True, guess: float = 2.5, var: float = 0.01) -> float:
        ranges = np.full(120, 8.0)
        if with_person:
            ranges[person] = 2.2  # the person's front surface: body centre 2.4 m
        if other is not None:
            ranges[edge] = other
        xy, _, refined = refiner.refine(np.array([guess, 0.0]), np.eye(2) * var, (-0.04, 0.1), ranges, angles,
                                        ranges < 7.9)
        assert refined
        return float(np.linalg.norm(xy))

    assert abs(refined_range(None) - 2.4) < 0.02
    assert abs(refined_range(1.6) - 2.4) < 0.02  # a corner nearer than the person
    assert abs(refined_range(3.0) - 2.4) < 0.02  # a wall behind the person
    assert abs(refined_range(1.6, with_person=False) - 1.8) < 0.02
    # a vague image estimate (sigma 1 m, as a robot's low box) nearer the wall keeps the nearest surface
    assert abs(refined_range(2.9, guess=3.0, var=0.5) - 2.4) < 0.02


def test_robot_surface_grows_past_a_box_that_covers_part_of_the_body() -> None:
    """A robot dog broadside at 0.8 m (a 0.6 m flat side, bearing 0.4 rad) whose box covers only its right
    part, as when the image's edge cuts it: growing the surface along the scan finds the body's centre;
    the growth stops at a range jump (a wall 3 m away) and at ``cluster_extent`` along a long wall."""
    angles = np.linspace(-np.pi, np.pi, 120, endpoint=False)  # 3 degrees apart, as the env's lidar
    side = 0.8 / np.cos(angles - 0.4)
    on_body = np.abs(0.8 * np.tan(angles - 0.4)) <= 0.3
    ranges = np.where(on_body, side, 3.0)
    guess, cov, box = 0.95 * np.array([np.cos(0.25), np.sin(0.25)]), np.eye(2) * 0.05, (0.25, 0.12)
    true_centre = 0.95 * np.array([np.cos(0.4), np.sin(0.4)])  # 0.15 m behind the side's middle
    plain, plain_cov, _ = LidarRefiner(body_radius=0.15).refine(guess, cov, box, ranges, angles, ranges < 7.9)
    grown, grown_cov, refined = LidarRefiner(body_radius=0.15, cluster_gap=0.2).refine(
        guess, cov, box, ranges, angles, ranges < 7.9)
    assert refined
    assert np.linalg.norm(plain - true_centre) > 0.1  # pulled toward the box
    assert np.linalg.norm(grown - true_centre) < 0.05
    # the spread is still the box's (a wider one would inflate the MPC's keep-out around a robot located well)
    np.testing.assert_allclose(np.linalg.eigvalsh(grown_cov), np.linalg.eigvalsh(plain_cov), rtol=0.05)
    wall = np.where(np.abs(angles) < 1.5, 0.8 / np.cos(angles), 3.0)  # a flat wall 0.8 m ahead, 3 m wide
    capped, _, _ = LidarRefiner(body_radius=0.15, cluster_gap=0.2, cluster_extent=0.7).refine(
        np.array([0.95, 0.0]), cov, (0.0, 0.05), wall, angles, wall < 7.9)
    uncapped, _, _ = LidarRefiner(body_radius=0.15, cluster_gap=0.2, cluster_extent=5.0).refine(
        np.array([0.95, 0.0]), cov, (0.0, 0.05), wall, angles, wall < 7.9)
    assert abs(np.arctan2(capped[1], capped[0])) < 0.05  # grown on both sides alike
    assert abs(np.linalg.norm(capped) - 0.97) < 0.02  # returns within +-0.35 m: mean range 0.82 m, + 0.15
    assert np.linalg.norm(uncapped) > 1.1  # without the cap it runs along the wall until the range steps
    with pytest.raises(ValueError, match="cluster_gap"):
        LidarRefiner(cluster_gap=-0.1)
    with pytest.raises(ValueError, match="cluster_extent"):
        LidarRefiner(cluster_extent=0.0)


def test_fusion_merges_one_person_seen_in_two_views_only() -> None:
    a = Detection("front", np.array([120.0, 10, 128, 60]), 0.9, floor_xy=np.array([2.0, -2.0]),
                  floor_cov=np.eye(2) * 0.04, embedding=np.array([1.0, 0.0]))
    b = Detection("right", np.array([0.0, 10, 20, 60]), 0.8, floor_xy=np.array([2.1, -2.1]),
                  floor_cov=np.eye(2) * 0.01, embedding=np.array([0.0, 1.0]))
    far = Detection("right", np.array([60.0, 10, 70, 60]), 0.7, floor_xy=np.array([0.0, -4.0]))
    same_view = Detection("front", np.array([100.0, 10, 110, 60]), 0.6, floor_xy=np.array([2.05, -2.0]))
    fused = fuse_views([a, b, far, same_view])
    assert len(fused) == 3
    merged = next(d for d in fused if len(d.extra["parts"]) == 2)
    assert {p[0] for p in merged.extra["parts"]} == {"front", "right"}
    assert merged.view == "right"  # the larger box
    assert merged.score == pytest.approx(0.9)
    np.testing.assert_allclose(merged.floor_xy, [2.08, -2.08], atol=1e-9)  # covariance-weighted
    assert np.linalg.norm(merged.embedding) == pytest.approx(1.0)


def test_box_iou() -> None:
    iou = box_iou(np.array([[0, 0, 10, 10]]), np.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30]]))
    np.testing.assert_allclose(iou[0], [1.0, 1 / 3, 0.0])


# --- detectors ------------------------------------------------------------------------------------------

DETECTORS = [OracleDetector, ClassicalDetector]


@pytest.mark.parametrize("factory", DETECTORS)
def test_detector_finds_person_in_front_and_nothing_in_empty_room(factory) -> None:
    detector = factory()
    assert isinstance(detector, Detector)
    obs = render(_scene(SyntheticPerson(3.0, 0.2, "red", "black")))
    dets = detector.detect(obs)
    assert len(dets) == 1
    det = dets[0]
    assert det.view == "front" and det.label == "person"
    truth = box_iou(det.box, _truth_box(obs, "front", 1000))[0, 0]
    assert truth > 0.6
    assert np.linalg.norm(det.floor_xy - [3.0, 0.2]) < 0.15
    assert detector.detect(render(_scene())) == []


def _truth_box(obs, view: str, seg_id: int) -> np.ndarray:
    rows, cols = np.nonzero(obs.segmentation[view] == seg_id)
    return np.array([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1], dtype=float)


def test_oracle_gives_no_floor_point_to_a_part_with_both_ends_hidden() -> None:
    """A person whose top and bottom are both hidden behind other bodies in a view (a sliver between two
    people's outlines) cannot be ranged from that view: its box's size says nothing about its distance."""
    obs = render(_scene(SyntheticPerson(3.0, 0.0, "red", "blue")))
    seg = obs.segmentation["front"].copy()
    (_, box, _), = mask_boxes(seg)
    x0, y0, x1, y1 = (int(v) for v in box)
    seg[y0 - 1, x0:x1] = seg[y1, x0:x1] = 1001  # another person just above and just below it
    obs = dataclasses.replace(obs, segmentation={**obs.segmentation, "front": seg})
    hidden, = [d for d in OracleDetector().detect(obs) if d.extra["seg_id"] == 1000]
    assert hidden.floor_xy is None
    ranged, = [d for d in OracleDetector(skip_unranged=False).detect(obs) if d.extra["seg_id"] == 1000]
    assert np.linalg.norm(ranged.floor_xy - [3.0, 0.0]) < 0.3
    seg[y0 - 1, x0:x1] = 0  # the top shows again: ranged from the top of the box
    obs = dataclasses.replace(obs, segmentation={**obs.segmentation, "front": seg})
    top, = [d for d in OracleDetector().detect(obs) if d.extra["seg_id"] == 1000]
    assert top.floor_xy is not None


@pytest.mark.parametrize("factory", DETECTORS)
def test_detector_fuses_person_on_the_seam_of_two_views(factory) -> None:
    obs = render(_scene(SyntheticPerson(2.5, -2.5, "green", "white")))
    assert {v for v in obs.segmentation if np.any(obs.segmentation[v] == 1000)} == {"front", "right"}
    dets = factory().detect(obs)
    assert len(dets) == 1
    assert np.linalg.norm(dets[0].floor_xy - [2.5, -2.5]) < 0.3


@pytest.mark.parametrize("factory", DETECTORS)
def test_detector_labels_robots(factory) -> None:
    obs = render(_scene(SyntheticPerson(4.0, 1.5, "blue", "grey"), robots=(SyntheticRobot(-2.0, 0.3),)))
    dets = factory().detect(obs)
    labels = sorted(d.label for d in dets)
    assert labels == ["person", "robot"]
    robot = next(d for d in dets if d.label == "robot")
    assert robot.view == "rear" and np.linalg.norm(robot.floor_xy - [-2.0, 0.3]) < 0.35


@pytest.mark.parametrize("factory", DETECTORS)
def test_robot_detections_use_the_robot_body_radius(factory) -> None:
    obs = render(_scene(SyntheticPerson(4.0, 1.5, "blue", "grey"), robots=(SyntheticRobot(-2.0, 0.3),)))
    default, wide = factory().detect(obs), factory(robot_body_radius=0.35).detect(obs)

    def floor_points(dets, label):
        return [d.floor_xy.tolist() for d in dets if d.label == label]

    assert floor_points(default, "person") == floor_points(wide, "person")
    (near,), (far,) = floor_points(default, "robot"), floor_points(wide, "robot")
    assert np.hypot(*far) - np.hypot(*near) >= 0.15  # 0.2 m farther (the refiner also averages a deeper span)
    assert abs(np.arctan2(far[1], far[0]) - np.arctan2(near[1], near[0])) < 0.05  # along the same bearing
    with pytest.raises(ValueError, match="robot_body_radius"):
        factory(robot_body_radius=-0.1)


@pytest.mark.parametrize("factory,floor", [(OracleDetector, 0.95), (ClassicalDetector, 0.7)])
def test_detectors_recall_people_in_random_scenes(factory, floor: float) -> None:
    """Recall over random scenes; the classical detector misses people the lidar cannot see (behind others)."""
    rng = np.random.default_rng(11)
    found = total = 0
    for _ in range(8):
        obs = render(random_scene(rng, n_people=3, max_distance=5.0), noise=3.0, rng=rng)
        truth = {sid for seg in obs.segmentation.values() for sid in np.unique(seg) if 1000 <= sid < 2000}
        dets = factory().detect(obs)
        for sid in truth:
            views = [v for v in obs.segmentation if np.any(obs.segmentation[v] == sid)]
            boxes = [(v, _truth_box(obs, v, sid)) for v in views]
            total += 1
            found += any(p[0] == v and box_iou(p[1], b)[0, 0] >= 0.5
                         for d in dets for p in d.extra["parts"] for v, b in boxes)
    assert found / total >= floor


def test_oracle_needs_segmentation() -> None:
    obs = render(_scene(SyntheticPerson(3.0, 0.0)), segmentation=False)
    with pytest.raises(PerceptionInputError, match="segmentation"):
        OracleDetector().detect(obs)


def test_oracle_places_a_person_whose_feet_are_hidden_by_a_robot() -> None:
    obs = render(_scene(SyntheticPerson(5.0, 0.0), robots=(SyntheticRobot(1.4, 0.0),)))
    person = next(d for d in OracleDetector().detect(obs) if d.label == "person")
    assert np.linalg.norm(person.floor_xy - [5.0, 0.0]) < 0.5


def test_oracle_keeps_a_robot_on_its_largest_part_when_a_sliver_disagrees() -> None:
    """A robot beside ours, whole in the left view and a sliver at the front view's edge whose lidar rays
    pass beside it and strike a wall 4.3 m away: the fused point stays on the robot (weighting both put
    it metres ahead), and the sliver is still listed among the parts."""
    obs = render(_scene(robots=(SyntheticRobot(0.25, 0.65),)))
    (robot_id,) = [int(s) for s in np.unique(obs.segmentation["left"]) if s >= 2000]
    lidar = obs.lidar.copy()
    lidar[(obs.lidar_angles > np.radians(36)) & (obs.lidar_angles < np.radians(46))] = 4.3
    walled = dataclasses.replace(obs, lidar=lidar)
    alone = OracleDetector().detect(walled)
    front = obs.segmentation["front"].copy()
    front[51:, :13] = robot_id
    sliver = dataclasses.replace(walled, segmentation={**obs.segmentation, "front": front})
    (plain,) = OracleDetector(fuse_distance=1e6).detect(sliver)
    (robot,) = OracleDetector().detect(sliver)
    assert np.linalg.norm(plain.floor_xy - alone[0].floor_xy) > 1.0  # the old fusion: near neither part
    np.testing.assert_allclose(robot.floor_xy, alone[0].floor_xy)
    assert sorted(view for view, _ in robot.extra["parts"]) == ["front", "left"]
    with pytest.raises(ValueError, match="fuse_distance"):
        OracleDetector(fuse_distance=0.0)


def test_lidar_clusters_split_at_range_jumps() -> None:
    angles = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    ranges = np.full(360, 8.0)
    ranges[(angles > 0.1) & (angles < 0.2)] = 3.0
    clusters = cluster_scan(ranges, angles, np.ones(360, bool))
    assert len(clusters) == 2
    widths = sorted((c.width, front) for c, front in clusters)
    assert widths[0][1] and widths[0][0] == pytest.approx(2 * 3.0 * np.sin(0.04), rel=0.3)
    assert not widths[1][1]  # the wall behind stands in front of nothing


def test_lidar_clusters_can_break_on_range_alone() -> None:
    """A person and one 0.25 m behind, side by side in bearing: 0.26 m apart point to point, one cluster
    with the default ``jump``; two with ``range_jump``, which also keeps a far body's sparse rays together."""
    angles = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    ranges = np.full(360, 8.0)
    ranges[(angles > 0.0) & (angles < 0.1)] = 4.0
    ranges[(angles >= 0.1) & (angles < 0.2)] = 4.25
    valid = ranges < 7.9
    assert len([c for c, _ in cluster_scan(ranges, angles, valid) if c.width < 1.0]) == 1
    bodies = sorted(len(c.indices) for c, _ in cluster_scan(ranges, angles, valid, range_jump=0.15) if c.width < 1.0)
    assert bodies == [int(np.sum((angles > 0.0) & (angles < 0.1))), int(np.sum((angles >= 0.1) & (angles < 0.2)))]
    sparse = np.linspace(-np.pi, np.pi, 120, endpoint=False)  # 3 degrees: 0.31 m between rays at 6 m
    far = np.where(np.abs(sparse - 0.5) < 0.06, 6.0, 9.0)
    assert all(len(c.indices) == 1 for c, _ in cluster_scan(far, sparse, far < 8.9) if c.width < 1.0)
    (body,) = [c for c, _ in cluster_scan(far, sparse, far < 8.9, range_jump=0.15) if c.width < 1.0]
    assert len(body.indices) == int(np.sum(np.abs(sparse - 0.5) < 0.06)) > 1


def test_lidar_clusters_wrap_round_and_a_no_return_neighbour_counts_as_behind() -> None:
    angles = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    ranges = np.full(360, 8.0)
    seam = np.abs(angles) > np.pi - 0.05  # a body straddling +-pi
    ranges[seam] = 2.0
    ranges[(angles > 1.0) & (angles < 1.1)] = 2.5  # a body with a no-return ray on its left
    valid = np.ones(360, bool)
    valid[np.flatnonzero(angles > 1.1)[0]] = False
    clusters = cluster_scan(ranges, angles, valid)
    bodies = [(c, front) for c, front in clusters if c.width < 1.0]
    assert len(bodies) == 2 and all(front for _, front in bodies)
    wrapped = next(c for c, _ in bodies if np.all(seam[c.indices]))
    assert sorted(wrapped.indices.tolist()) == np.flatnonzero(seam).tolist()  # one cluster across the seam
    assert np.allclose(np.linalg.norm(wrapped.points, axis=1), 2.0)


def test_lidar_cluster_beside_an_occluder_counts_in_front_only_on_both_sides() -> None:
    angles = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    ranges = np.full(360, 3.0)
    ranges[(angles > 0.0) & (angles < 0.1)] = 6.0  # a body seen past an occluder's edge ...
    ranges[(angles >= 0.1) & (angles < 0.3)] = 1.0  # ... right beside it, much nearer
    ranges[(angles > -0.5) & (angles < -0.4)] = 4.0  # a body behind the wall line: in front of nothing
    body = (angles > 0.0) & (angles < 0.1)
    deep = (angles > -0.5) & (angles < -0.4)

    def front_of(mask, both_sides):
        found = [front for c, front in cluster_scan(ranges, angles, np.ones(360, bool), both_sides=both_sides)
                 if np.array_equal(np.sort(c.indices), np.flatnonzero(mask))]
        assert len(found) == 1
        return found[0]

    assert not front_of(body, False) and not front_of(body, True)  # 3 m wall on its right is nearer too
    ranges[np.flatnonzero(body)[0] - 1] = 9.0  # open behind it on the right: half visible beside the occluder
    assert front_of(body, False) and front_of(body, True)
    assert not front_of(deep, False)


def test_view_cues_mean_lab_is_the_box_mean_of_opencv_lab() -> None:
    obs = render(_scene(SyntheticPerson(3.0, 0.0)))
    image = np.asarray(obs.images["front"])
    cues = _ViewCues(image, obs.cameras["front"], 0.022)
    box = np.array([10.2, 20.7, 41.5, 60.0])
    lab = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2LAB).astype(float)
    np.testing.assert_array_equal(cues.mean_lab(box), lab[20:60, 10:42].reshape(-1, 3).mean(axis=0))
    edge = cues.mean_lab(np.array([image.shape[1] - 0.5, 0.0, image.shape[1], 5.0]))  # one column wide
    np.testing.assert_allclose(edge, lab[0:5, -1:].reshape(-1, 3).mean(axis=0))
    np.testing.assert_array_equal(cues.mean_lab(np.array([image.shape[1], 0.0, image.shape[1], 5.0])), np.zeros(3))
    assert cues.mean_lab(None) is None


def test_view_cues_skin_fraction_is_the_same_from_the_top_band_and_the_whole_view() -> None:
    """The skin integral image starts with the view's top part and grows to the whole view when a query
    reaches lower; either way a box's skin fraction is its mask's mean."""
    from comatrack.perception.appearance import skin_image
    obs = render(_scene(SyntheticPerson(1.5, 0.0), SyntheticPerson(3.0, 0.8)))
    image = np.asarray(obs.images["front"])
    mask = skin_image(image).astype(float)
    cues = _ViewCues(image, obs.cameras["front"], 0.022)
    high, low = np.array([20.0, 2.0, 90.0, 30.0]), np.array([5.0, 20.0, 120.0, 95.0])  # low: across the band
    assert cues.skin_fraction(high) == mask[2:30, 20:90].mean() > 0
    assert cues.skin_integral(30).shape[0] < image.shape[0] + 1  # only the top band so far
    assert cues.skin_fraction(low) == mask[20:95, 5:120].mean() > 0
    assert cues.skin_integral(95).shape == (image.shape[0] + 1, image.shape[1] + 1)
    assert cues.skin_fraction(high) == mask[2:30, 20:90].mean()


# --- bad input ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("factory", DETECTORS)
def test_wrong_image_shape_raises_clear_error(factory) -> None:
    obs = render(_scene(SyntheticPerson(3.0, 0.0)))
    images = dict(obs.images)
    images["left"] = images["left"][:, :, 0]
    bad = dataclasses.replace(obs, images=images)
    if factory is OracleDetector:
        segs = dict(obs.segmentation)
        segs["left"] = segs["left"][:10]
        bad = dataclasses.replace(obs, segmentation=segs)
    with pytest.raises(PerceptionInputError, match="left"):
        factory().detect(bad)


@pytest.mark.parametrize("factory", DETECTORS)
def test_missing_view_raises_clear_error(factory) -> None:
    obs = render(_scene(SyntheticPerson(3.0, 0.0)))
    cameras = {k: v for k, v in obs.cameras.items() if k != "rear"}
    with pytest.raises(PerceptionInputError, match="rear"):
        factory().detect(dataclasses.replace(obs, cameras=cameras))


@pytest.mark.parametrize("factory", DETECTORS)
def test_nan_lidar_is_ignored_not_fatal(factory) -> None:
    obs = render(_scene(SyntheticPerson(3.0, 0.0)))
    lidar = obs.lidar.copy()
    lidar[::3] = np.nan
    dets = factory().detect(dataclasses.replace(obs, lidar=lidar))
    assert len(dets) == 1 and np.all(np.isfinite(dets[0].floor_xy))
    all_nan = dataclasses.replace(obs, lidar=np.full_like(lidar, np.nan))
    assert isinstance(factory().detect(all_nan), list)


def test_clean_lidar_rejects_mismatched_shapes() -> None:
    obs = render(_scene())
    with pytest.raises(PerceptionInputError, match="angles"):
        clean_lidar(dataclasses.replace(obs, lidar_angles=obs.lidar_angles[:-1]))


# --- configs and registry -------------------------------------------------------------------------------

@pytest.mark.parametrize("kind,name,param,value", [
    ("detector", "oracle", "min_pixels", 0),
    ("detector", "hsv", "skin_threshold", 2.0),
    ("detector", "classical", "jump", -1.0),
    ("embedder", "hsv", "hue_bins", 1),
    ("grounder", "keyword", "temperature", 0.0),
])
def test_invalid_parameters_raise_naming_the_parameter(kind: str, name: str, param: str, value) -> None:
    with pytest.raises(ValueError, match=param):
        registry.build(kind, name, **{param: value})


def test_unknown_parameter_raises() -> None:
    with pytest.raises(ValueError, match="bogus"):
        registry.build("detector", "oracle", bogus=1)


def test_registry_builds_protocol_instances() -> None:
    assert isinstance(registry.build("detector", "hsv"), Detector)
    assert isinstance(registry.build("embedder", "hsv"), Embedder)
    assert isinstance(registry.build("grounder", "keyword"), Grounder)


# --- appearance and grounding ---------------------------------------------------------------------------

def test_hsv_embedding_same_person_two_viewpoints_is_closer_than_another_person() -> None:
    embedder = HSVEmbedder()
    a = SyntheticPerson(3.0, 0.5, "blue", "black")
    other = SyntheticPerson(-2.5, -1.0, "purple", "grey")
    first = render(SyntheticScene(people=(a, other), shading={1000: 1.0, 1001: 0.9}))
    moved = dataclasses.replace(a, x=0.5, y=4.0, yaw=2.0)
    second = render(SyntheticScene(people=(moved,), shading={1000: 0.8}))
    e1 = {d.extra["seg_id"]: d for d in embedder.embed(first, OracleDetector().detect(first))}
    e2 = embedder.embed(second, OracleDetector().detect(second))[0]
    assert e2.view == "left" and e1[1000].view == "front"
    same = float(e1[1000].embedding @ e2.embedding)
    different = float(e1[1001].embedding @ e2.embedding)
    assert same > different + 0.2
    assert np.linalg.norm(e2.embedding) == pytest.approx(1.0, abs=1e-5)


def test_hsv_embedding_raises_for_missing_image() -> None:
    obs = render(_scene(SyntheticPerson(3.0, 0.0)))
    dets = OracleDetector().detect(obs)
    with pytest.raises(PerceptionInputError, match="front"):
        HSVEmbedder().embed(dataclasses.replace(obs, images={}), dets)


@pytest.mark.parametrize("text,expected", [
    ("Follow the person in the red shirt and black trousers", ("red", "black", False)),
    ("Track the man wearing a shirt that is red and pants that are black", ("red", "black", False)),
    ("Chase whoever has blue jeans, a yellow t-shirt and a red cap", ("yellow", "blue", True)),
    ("Stay behind the one dressed in green and gray", ("green", "grey", False)),
    ("Follow the first person in your line of sight", (None, None, False)),
])
def test_parse_instruction(text: str, expected) -> None:
    attrs = parse_instruction(text)
    assert (attrs.upper, attrs.lower, attrs.hat) == expected


@pytest.mark.parametrize("factory", DETECTORS)
def test_keyword_grounder_picks_described_person_among_distractors(factory) -> None:
    people = (SyntheticPerson(3.0, 0.8, "red", "black"), SyntheticPerson(3.5, -1.0, "black", "red"),
              SyntheticPerson(-3.0, 1.0, "green", "blue"), SyntheticPerson(1.0, 3.0, "red", "blue"))
    obs = render(SyntheticScene(people=people), noise=2.0)
    dets = factory().detect(obs)
    assert len(dets) == 4
    grounder = KeywordGrounder()
    for text, want in [("Follow the person in the red shirt and black trousers", (3.0, 0.8)),
                       ("Pursue the man in black top and red pants", (3.5, -1.0)),
                       ("Go after whoever wears blue jeans and a green jacket", (-3.0, 1.0))]:
        scores = grounder.score(text, obs, dets)
        best = dets[int(np.argmax(scores))]
        assert np.linalg.norm(best.floor_xy - want) < 0.5, text
    neutral = grounder.score("Follow the first person in your line of sight", obs, dets)
    assert np.allclose(neutral, neutral[0])


def test_keyword_grounder_scores_robots_zero() -> None:
    obs = render(_scene(SyntheticPerson(3.0, 0.0, "red", "black"), robots=(SyntheticRobot(-2.0, 0.0),)))
    dets = OracleDetector().detect(obs)
    scores = KeywordGrounder().score("Follow the red shirt", obs, dets)
    assert scores[[d.label == "robot" for d in dets].index(True)] == 0.0
    assert scores.max() > 0.3


# --- evaluation helpers ---------------------------------------------------------------------------------

def _frame(obs, people):
    """A labelled frame (as the sim collector makes) from a synthetic observation."""
    from comatrack.contract import VIEWS
    from comatrack.learning.perception_data import Frame

    data = {
        "rgb": np.stack([obs.images[v] for v in VIEWS]), "segmentation": np.stack([obs.segmentation[v] for v in VIEWS]),
        "lidar": obs.lidar, "lidar_angles": obs.lidar_angles, "lidar_max_range": np.array([obs.lidar_max_range]),
        "odometry": obs.odometry, "intrinsics": np.stack([obs.cameras[v].intrinsics for v in VIEWS]),
        "extrinsics": np.stack([obs.cameras[v].extrinsics for v in VIEWS]),
        "image_size": np.array([obs.cameras["front"].width, obs.cameras["front"].height]), "instruction": "",
    }
    labels = {1000 + i: {"xy": np.array([p.x, p.y]), "appearance": {"shirt": p.shirt, "trousers": p.trousers}}
              for i, p in enumerate(people)}
    return Frame(obs=data, people=labels, target=1000, episode=0, step=0)


def test_detection_scoring_counts_hits_misses_and_false_alarms() -> None:
    from comatrack.learning.perception_eval import DetectionStats, score_detections

    people = (SyntheticPerson(3.0, 0.5, "red", "black"), SyntheticPerson(-3.0, 1.0, "blue", "white"))
    frame = _frame(render(_scene(*people)), people)
    dets = OracleDetector().detect(frame.observation)
    stats = DetectionStats()
    matched = score_detections(frame, dets, stats)
    assert (stats.tp, stats.fp, stats.fn) == (2, 0, 0) and set(matched) == {1000, 1001}
    assert max(stats.floor_errors) < 0.15
    spurious = Detection("left", np.array([10.0, 10, 20, 40]), 0.9, extra={"parts": (("left", np.array([10.0, 10, 20, 40])),)})
    stats = DetectionStats()
    score_detections(frame, [dets[0], spurious], stats)
    assert (stats.tp, stats.fp, stats.fn) == (1, 1, 1)
    summary = stats.summary()
    assert summary["precision"] == pytest.approx(0.5) and summary["recall"] == pytest.approx(0.5)


def test_detection_scoring_counts_crowded_people_apart() -> None:
    from comatrack.learning.perception_eval import DetectionStats, score_detections

    # two people side by side (0.5 m apart) and one alone
    people = (SyntheticPerson(3.0, 0.25, "red", "black"), SyntheticPerson(3.0, -0.25, "blue", "white"),
              SyntheticPerson(-3.0, 1.0, "green", "black"))
    frame = _frame(render(_scene(*people)), people)
    dets = OracleDetector().detect(frame.observation)
    stats = DetectionStats()
    score_detections(frame, dets, stats)
    assert (stats.crowded_tp, stats.crowded_fn) == (2, 0) and stats.tp == 3
    stats = DetectionStats()
    score_detections(frame, [d for d in dets if d.extra["seg_id"] != 1001], stats)  # one of the pair missed
    assert (stats.crowded_tp, stats.crowded_fn) == (1, 1) and stats.fn == 1
    assert stats.summary()["recall_crowded"] == pytest.approx(0.5)
    assert np.isnan(DetectionStats().summary()["recall_crowded"])


def test_detection_scoring_of_robots_counts_only_robots() -> None:
    from comatrack.learning.perception_eval import DetectionStats, score_detections

    people = (SyntheticPerson(3.0, 0.5, "red", "black"),)
    frame = _frame(render(_scene(*people, robots=(SyntheticRobot(2.0, -1.0), SyntheticRobot(-2.5, 0.5)))), people)
    dets = OracleDetector().detect(frame.observation)
    robots = [d for d in dets if d.label == "robot"]
    assert len(robots) == 2
    stats = DetectionStats()
    score_detections(frame, dets, stats, label="robot")
    assert (stats.tp, stats.fp, stats.fn) == (2, 0, 0) and not stats.floor_errors
    stats = DetectionStats()
    score_detections(frame, [d for d in dets if d is not robots[0]], stats, label="robot")
    assert (stats.tp, stats.fp, stats.fn) == (1, 0, 1)
    people_only = DetectionStats()
    score_detections(frame, dets, people_only)
    assert (people_only.tp, people_only.fp, people_only.fn) == (1, 0, 0)


def test_box_bearings_are_taken_about_the_robot_origin_for_a_camera_mounted_off_it() -> None:
    camera = make_cameras(width=640, height=480, mount_offset=0.2)["front"]  # 0.2 m ahead of the origin
    person = np.array([2.0, -0.5])
    box = cylinder_box(camera, person, 0.25, 0.0, 1.75)
    centre, half = box_bearings(camera, box, float(np.linalg.norm(person)))
    assert abs(centre - np.arctan2(person[1], person[0])) < np.radians(0.5)
    assert abs(half - np.arcsin(0.25 / np.linalg.norm(person))) < np.radians(0.3)
    from_camera, _ = box_bearings(camera, box)  # the rays' own directions: the bearing seen from the camera
    assert abs(from_camera - np.arctan2(person[1], person[0] - 0.2)) < np.radians(0.5)
    assert abs(from_camera - centre) > np.radians(1.0)


def test_box_bearings_ignore_the_distance_for_a_camera_at_the_origin_or_a_box_cut_by_the_image_side() -> None:
    at_origin = make_cameras(width=640, height=480, mount_offset=0.0)["front"]
    box = cylinder_box(at_origin, np.array([2.0, -0.5]), 0.25, 0.0, 1.75)
    assert box_bearings(at_origin, box, 2.06) == box_bearings(at_origin, box)
    offset = make_cameras(width=640, height=480, mount_offset=0.2)["front"]
    sliver = np.array([0.0, 100.0, 6.0, 300.0])  # touches the left edge: only part of a body shows
    assert box_bearings(offset, sliver, 2.0) == box_bearings(offset, sliver)
    inside = np.array([300.0, 100.0, 340.0, 300.0])
    assert box_bearings(offset, inside, 0.1) == box_bearings(offset, inside)  # nearer than the camera: unreachable


def test_feet_hidden_behind_a_box_that_reaches_lower() -> None:
    from comatrack.perception.projection import feet_hidden

    person = np.array([60.0, 20.0, 66.0, 60.0])
    robot = np.array([50.0, 50.0, 90.0, 90.0])  # nearer: its bottom is lower, and it covers the feet
    assert feet_hidden(person, [robot])
    assert not feet_hidden(person, [])
    assert not feet_hidden(person, [np.array([70.0, 50.0, 90.0, 90.0])])  # beside the feet, not over them
    assert not feet_hidden(person, [np.array([50.0, 30.0, 90.0, 60.0])])  # ends where the person does: behind
    assert not feet_hidden(np.array([60.0, 20.0, 66.0, 95.0]), [robot])  # the person reaches lower: in front


@pytest.mark.parametrize("flags, message", [
    (["--families", "oracle,foo"], "unknown perception family 'foo'"),
    (["--every", "0"], "--every must be at least 1"),
    (["--families", "classical", "--set", "detector.nope=1"], "unknown ClassicalDetectorConfig parameter(s) nope"),
])
def test_eval_perception_stops_on_bad_arguments_before_rendering(flags, message, capsys, monkeypatch):
    import comatrack.learning.perception_data as perception_data
    from comatrack.learning.perception_eval import main

    monkeypatch.setattr(perception_data, "collect", lambda *a, **k: pytest.fail("rendered frames first"))
    with pytest.raises(SystemExit) as stop:
        main(flags)
    assert stop.value.code == 2 and message in capsys.readouterr().err
