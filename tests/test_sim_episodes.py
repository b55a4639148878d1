"""Episode schema round trip, clear errors on malformed files, deterministic generation."""

import json

import pytest

from comatrack.sim.episodes import EpisodeFormatError, load_episodes, packaged_episodes, save_episodes
from comatrack.sim.generate import sample_episode, suite_family
from comatrack.sim.instructions import GENERIC_TEMPLATES


def test_round_trip(tmp_path, dt_episode, duel_episode):
    path = tmp_path / "eps.json"
    save_episodes([dt_episode, duel_episode], path)
    assert load_episodes(path) == [dt_episode, duel_episode]


def test_generation_is_deterministic_and_seed_dependent():
    assert sample_episode("dt", "train", 3, seed=1) == sample_episode("dt", "train", 3, seed=1)
    assert sample_episode("dt", "train", 3, seed=1) != sample_episode("dt", "train", 3, seed=2)


def test_suites_have_their_people_and_opponents():
    dt = sample_episode("dt", "train", 0, seed=0)
    assert 1 <= len(dt.distractors) <= 7
    target = dt.target.appearance
    assert all((d.appearance.shirt, d.appearance.trousers) != (target.shirt, target.trousers) for d in dt.distractors)
    assert target.shirt in dt.instruction and target.trousers in dt.instruction
    at = sample_episode("at", "train", 2, seed=0)
    assert all(d.appearance == at.target.appearance for d in at.distractors)
    stt = sample_episode("stt", "train", 0, seed=0)
    assert stt.distractors == () and stt.opponent is None
    duel = sample_episode("duel-competitive", "train", 0, seed=0)
    assert duel.opponent.mode == "competitive" and suite_family("duel-competitive") == "stt"


def test_test_split_uses_unseen_phrasings_and_scenes():
    train = [sample_episode("stt", "train", i, seed=0) for i in range(4)]
    test = [sample_episode("stt", "test", i, seed=0) for i in range(4)]
    seen = {t.format(verb="X", verb_lower="x").split("X")[-1].split("x")[0] for t in GENERIC_TEMPLATES["seen"]}
    assert all(e.instruction_phrasing == "seen" for e in train)
    assert all(e.instruction_phrasing == "unseen" for e in test)
    assert {e.scene_seed for e in train}.isdisjoint({e.scene_seed for e in test})
    assert seen  # the template pools are non-empty


def _write(tmp_path, data):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize("mutate, field", [
    (lambda e: e.pop("instruction"), "instruction: missing"),
    (lambda e: e.update(suite="maze"), ".suite"),
    (lambda e: e["target"].update(speed=9.0), "target.speed"),
    (lambda e: e["target"].update(wait_steps=2), "target.wait_steps"),
    (lambda e: e["target"]["appearance"].update(shirt="chartreuse"), "target.appearance"),
    (lambda e: e.update(tracker_start=[1, 2]), "tracker_start"),
    (lambda e: e["distractors"].append({"appearance": {}}), "distractors[0].appearance"),
    (lambda e: e.update(reference_length="long"), "reference_length"),
    (lambda e: e.update(tracker_start=[float("nan"), 1.0, 0.0]), "tracker_start: expected a list of 3 finite"),
    (lambda e: e["target"].update(route=[[float("inf"), 1.0]]), "target.route[0]: expected a list of 2 finite"),
    (lambda e: e.update(seed="abc"), "].seed: expected int"),
    (lambda e: e.update(seed=2.7), "].seed: expected int"),
    (lambda e: e.update(extras=[1, 2]), "].extras: expected dict"),
])
def test_malformed_episode_names_the_field(tmp_path, stt_episode, mutate, field):
    data = stt_episode.to_dict()
    mutate(data)
    path = _write(tmp_path, {"version": 1, "episodes": [data]})
    with pytest.raises(EpisodeFormatError, match=field.replace("[", r"\[").replace("]", r"\]")):
        load_episodes(path)


def test_bad_files(tmp_path, stt_episode):
    with pytest.raises(EpisodeFormatError, match="version"):
        load_episodes(_write(tmp_path, {"version": 99, "episodes": []}))
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(EpisodeFormatError, match="not valid JSON"):
        load_episodes(tmp_path / "junk.json")
    with pytest.raises(FileNotFoundError):
        load_episodes(tmp_path / "missing.json")
    duel = stt_episode.to_dict() | {"suite": "duel-random"}
    with pytest.raises(EpisodeFormatError, match="opponent"):
        load_episodes(_write(tmp_path, {"version": 1, "episodes": [duel]}))


@pytest.mark.parametrize("suite", ["stt", "dt", "at", "duel-static", "duel-random", "duel-competitive"])
def test_packaged_test_splits_load(suite):
    episodes = load_episodes(packaged_episodes(suite, "test"))
    assert len(episodes) >= 100
    assert all(e.split == "test" and e.suite == suite and e.reference_length >= 1 for e in episodes)
