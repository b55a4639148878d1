"""Floor-point error of the ``oracle`` and ``classical`` detectors on synthetic scenes whose cameras sit
off the robot's centre, with box bearings taken about the centre (as the detectors do) and about each
camera (the rays' own directions, as before 7be922a), both in this run.

    python benchmarks/floor_error.py [--scenes 150] [--people 4] [--offsets 0,0.2,0.3] [--seed 7]

Each person detection with a floor point is matched to the nearest true person; prints the median and
90th percentile of that distance (m) and the share farther than 0.3 m.
"""

from __future__ import annotations

import argparse
import contextlib
from typing import Iterator

import numpy as np

import comatrack.perception.classical as classical
import comatrack.perception.projection as projection
from comatrack.perception import ClassicalDetector, OracleDetector
from comatrack.perception.synthetic import make_cameras, random_scene, render

DETECTORS = {"oracle": OracleDetector, "classical": ClassicalDetector}


@contextlib.contextmanager
def camera_centred_bearings() -> Iterator[None]:
    """Within the body, both detectors read box bearings from the rays' own directions."""
    centred = projection.box_bearings
    about_camera = lambda camera, box, distance=None: centred(camera, box)  # noqa: E731
    projection.box_bearings = classical.box_bearings = about_camera
    try:
        yield
    finally:
        projection.box_bearings = classical.box_bearings = centred


def floor_errors(detector, observations, truths) -> np.ndarray:
    errors = []
    for observation, truth in zip(observations, truths):
        for det in detector.detect(observation):
            if det.label == "person" and det.floor_xy is not None:
                errors.append(float(np.min(np.linalg.norm(truth - det.floor_xy, axis=1))))
    return np.array(errors)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=150)
    parser.add_argument("--people", type=int, default=4)
    parser.add_argument("--offsets", default="0,0.2,0.3", help="camera mount offsets from the centre (m)")
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    print("detector   offset  bearings      detections  median   p90   > 0.3 m")
    for offset in (float(v) for v in args.offsets.split(",")):
        rng = np.random.default_rng(args.seed)
        cameras = make_cameras(mount_offset=offset)
        scenes = [random_scene(rng, n_people=args.people) for _ in range(args.scenes)]
        observations = [render(scene, cameras) for scene in scenes]
        truths = [np.array([[p.x, p.y] for p in scene.people]) for scene in scenes]
        for name, factory in DETECTORS.items():
            for bearings in ("about centre", "about camera"):
                context = camera_centred_bearings() if bearings == "about camera" else contextlib.nullcontext()
                with context:
                    errors = floor_errors(factory(), observations, truths)
                print(f"{name:<10} {offset:>5.2f}   {bearings:<13} {len(errors):>10}  {np.median(errors):.3f}  "
                      f"{np.quantile(errors, 0.9):.3f}  {100 * np.mean(errors > 0.3):5.1f} %")


if __name__ == "__main__":
    main()
