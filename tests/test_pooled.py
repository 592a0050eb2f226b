"""The counts `evaluate` pools over conditions, and `--summarize` on the JSON it writes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from profiling.evaluate import main as evaluate_main
from profiling.pooled import pooled, pooled_table

RESULTS = Path(__file__).resolve().parents[1] / "profiling" / "results"


def _outcome(collision: bool, success: bool, t: float | None) -> dict:
    return {"collision": collision, "success": success, "time_to_success_s": t}


def _entries() -> list[dict]:
    """Two scenes: a blocked one (two conditions, one infeasible) and a clear one."""
    return [
        {
            "scene": 0,
            "kind": "blocked",
            "episodes": {
                "0": {
                    "conditions": {
                        "orbit25": {
                            "feasible": {"guard": True},
                            "outcomes": {
                                "unshielded": _outcome(True, True, 2.0),
                                "deployed": _outcome(False, True, 5.0),
                            },
                        },
                        "shuttle300": {
                            "feasible": {"guard": False},
                            "outcomes": {
                                "unshielded": _outcome(True, True, 2.0),
                                "deployed": _outcome(True, False, None),
                            },
                        },
                    }
                }
            },
        },
        {
            "scene": 1,
            "kind": "clear",
            "episodes": {
                "1": {
                    "conditions": {
                        "orbit25": {
                            "feasible": {"guard": True},
                            "outcomes": {
                                "unshielded": _outcome(False, True, 2.0),
                                "deployed": _outcome(False, True, 3.0),
                            },
                        },
                    }
                },
                "2": {
                    "conditions": {
                        "orbit25": {
                            "feasible": {"guard": True},
                            "outcomes": {
                                "unshielded": _outcome(False, True, 2.0),
                                "deployed": _outcome(False, False, None),
                            },
                        },
                    }
                },
            },
        },
    ]


def test_counts_pool_every_condition_and_keep_infeasible_episodes_out_of_the_feasible_ones():
    p = pooled(_entries(), ["unshielded", "deployed"])
    d = p["deployed"]
    assert (d.episodes, d.feasible, d.collisions, d.feasible_collisions) == (4, 3, 1, 0)
    assert d.feasible_successes == 2
    assert (d.by_kind["blocked"].feasible, d.by_kind["blocked"].ratios) == (1, [2.5])
    assert (d.by_kind["clear"].feasible, d.by_kind["clear"].successes) == (2, 1)
    assert d.by_kind["clear"].ratios == [1.5]  # the failed episode has no ratio
    assert d.by_condition["orbit25"].feasible == 3 and "shuttle300" not in d.by_condition
    u = p["unshielded"]
    assert (u.collisions, u.feasible_collisions, u.by_kind["blocked"].ratios) == (2, 1, [])


def test_the_table_names_counts_and_episodes():
    table = pooled_table({"0.15": pooled(_entries(), ["unshielded", "deployed"])})
    row = next(line for line in table.splitlines() if "`deployed`" in line)
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[:6] == ["0.15", "`deployed`", "3 of 4", "0 of 3", "1 of 4", "66.7 %"]
    assert cells[6] == "100.0 % of 1, 2.50x (1)"  # blocked
    assert cells[7] == "50.0 % of 2, 1.50x (1)"  # clear


def test_an_outcome_missing_for_a_configuration_is_named():
    with pytest.raises(ValueError, match=r"scene 0.*'oracle'"):
        pooled(_entries(), ["deployed", "oracle"])


@pytest.mark.parametrize("name", ["evaluate_2121_speeds.json", "evaluate_detour.json"])
def test_summarize_reprints_a_committed_json_with_its_counts(name, capsys):
    doc = json.loads((RESULTS / name).read_text())
    assert evaluate_main(["--summarize", str(RESULTS / name)]) == 0
    out = capsys.readouterr().out
    docs = list(doc["by_speed"].values()) if "by_speed" in doc else [doc]
    last = f"`{list(docs[0]['results'])[-1]}`"
    episodes = sum(
        len(e["conditions"]) for d in docs for s in d["scene_entries"] for e in s["episodes"].values()
    )
    assert "## Counts over every condition" in out
    rows = [line for line in out.splitlines() if line.startswith("| ") and f"| {last} |" in line]
    assert sum(int(r.split("|")[3].split(" of ")[1]) for r in rows) == episodes


def test_summarize_refuses_a_file_that_is_not_an_evaluate_json(tmp_path, capsys):
    bad = tmp_path / "x.json"
    bad.write_text(json.dumps({"seed": 1}))
    assert evaluate_main(["--summarize", str(bad)]) == 2
    assert f"--summarize {bad}: not an evaluate JSON" in capsys.readouterr().err
