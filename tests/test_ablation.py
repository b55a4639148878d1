"""The stage grid of ``comatrack ablate``."""

import json

import pytest

from comatrack.ablation import Cell, ablation_table, grid
from comatrack.cli import main


def test_grid_is_the_product_of_the_axes():
    cells = grid({"perception": ["classical", "learned"], "memory": ["kalman", "none"], "proposer": ["pursuit"],
                  "safety": ["mpc", "none"]})
    assert len(cells) == 8 and len({c.slug for c in cells}) == 8
    assert Cell("classical", "none", "pursuit", "mpc") in cells


def test_axis_left_out_keeps_the_family_stage():
    (cell,) = grid({"perception": ["learned"]})
    assert (cell.memory, cell.proposer, cell.safety) == ("kalman", "flow", "mpc")


@pytest.mark.parametrize("values, message", [({"planner": ["x"]}, "unknown ablation axis planner"),
                                             ({"perception": ["hsv"]}, "unknown perception family hsv")])
def test_bad_grid_is_named(values, message):
    with pytest.raises(ValueError, match=message):
        grid(values)


def test_ablate_command_writes_a_table_per_cell(tmp_path):
    out = tmp_path / "ablate"
    code = main(["ablate", "--suite", "stt", "--split", "val", "--perception", "classical", "--memory", "kalman,none",
                 "--proposer", "pursuit", "--safety", "mpc", "--episodes", "1", "--out", str(out), "--quiet"])
    assert code == 0
    table = (out / "ablation.md").read_text()
    assert "| classical | kalman | pursuit | mpc |" in table and "| classical | none | pursuit | mpc |" in table
    record = json.loads((out / "classical-none-pursuit-mpc" / "episodes.jsonl").read_text())
    assert record["policy"] == "classical --set memory=none --set proposer=pursuit --set safety=mpc"


def test_oracle_detector_without_segmentation_is_a_clear_error(tmp_path):
    code = main(["bench", "--suite", "stt", "--split", "val", "--policy", "classical", "--set", "detector=oracle",
                 "--episodes", "1", "--out", str(tmp_path / "b"), "--quiet"])
    assert code == 2


def test_table_lists_intervals():
    summary = {"suite": "dt", "split": "test", "episodes": 2, "SR": 50.0, "SR_ci": [0.0, 100.0], "TR": 40.0,
               "TR_ci": [10.0, 70.0], "CR": 0.0, "CR_ci": [0.0, 0.0]}
    table = ablation_table([(Cell("oracle", "kalman", "pursuit", "mpc"), summary)])
    assert "| oracle | kalman | pursuit | mpc | 50.0 [0.0, 100.0] | 40.0 [10.0, 70.0] | 0.0 [0.0, 0.0] |" in table


def test_one_at_a_time_swaps_a_single_stage_per_cell():
    from comatrack.ablation import one_at_a_time

    cells = one_at_a_time({"perception": ["classical"], "memory": ["kalman", "none"], "proposer": ["flow"],
                           "safety": ["none"]})
    base = Cell("classical", "kalman", "pursuit", "mpc")
    assert cells == [base, Cell("classical", "none", "pursuit", "mpc"), Cell("classical", "kalman", "flow", "mpc"),
                     Cell("classical", "kalman", "pursuit", "none")]
