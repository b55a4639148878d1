"""Each example's run() on a tiny budget."""

import importlib.util
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def load(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_quickstart(tmp_path):
    outcome = load("01_quickstart").run(suite="stt", split="val", episode=0, video=str(tmp_path / "q.mp4"),
                                        max_steps=10)
    assert outcome["steps"] <= 10 and (tmp_path / "q.mp4").exists()


def test_swap_stages():
    results = load("02_swap_stages").run(suite="stt", episodes=1, max_steps=8,
                                         variants={"oracle": [], "memory=none": ["memory=none"]})
    assert set(results) == {"oracle", "memory=none"} and all(r["episodes"] == 1 for r in results.values())


def test_custom_stage():
    module = load("04_custom_stage")
    outcome = module.run(max_steps=8)
    assert outcome["steps"] <= 8
    from comatrack import registry

    assert registry.lookup("proposer", "straight-line") is module.StraightLineProposer


def test_train_proposer(tmp_path):
    result = load("03_train_proposer").run(out=str(tmp_path), train_episodes=1, epochs=2, hidden=16,
                                           eval_episodes=1, max_steps=12)
    assert Path(result["checkpoint"]).exists() and Path(result["checkpoint"]).with_suffix(".csv").exists()
    assert all(loss == loss and loss > 0 for loss in result["losses"])  # finite, positive flow-matching loss
    assert result["summary"]["episodes"] == 1
