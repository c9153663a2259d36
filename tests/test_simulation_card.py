"""Dataset-card figures: grasp trials split by what the top-layer object rests on, by hand."""

from __future__ import annotations

from stackgrasp.simulation.card import format_grasp_support, format_statistics, grasp_support_statistics


def _obj(rests_on, outcomes, top=True):
    return {
        "top_layer": top,
        "rests_on": rests_on,
        "grasps": [{"success": o == "success", "outcome": o, "rect": [0, 0, 1, 1, 0], "touched_others": False} for o in outcomes],
    }


def test_grasp_support_statistics_by_hand():
    recs = [
        {"objects": [
            _obj([0], ["success", "blocked", "slipped"]),               # table: graspable
            _obj([0, 3], ["empty", "empty"]),                           # on another object (and the table): not graspable
            _obj([2], ["success", "success", "collision", "slipped"]),  # on another object: graspable
            _obj([0], ["success"], top=False),                          # occluded: not counted
            {"top_layer": True, "rests_on": [0]},                       # no trials: not counted
        ]},
        {"objects": [_obj([], ["slipped"])]},                         # rests on nothing recorded: counted with the table
    ]
    g = grasp_support_statistics(recs)
    assert g["table"]["objects"] == 2 and g["table"]["graspable"] == 1 and g["table"]["graspable_share"] == 0.5
    assert g["table"]["trials"] == 4 and g["table"]["successes"] == 1 and g["table"]["trial_success"] == 0.25
    assert g["table"]["outcomes"] == {"success": 1, "collision": 0, "blocked": 1, "empty": 0, "slipped": 2}
    assert g["objects"]["objects"] == 2 and g["objects"]["graspable"] == 1
    assert g["objects"]["trials"] == 6 and g["objects"]["successes"] == 2
    assert g["objects"]["outcomes"] == {"success": 2, "collision": 1, "blocked": 0, "empty": 2, "slipped": 1}
    text = format_grasp_support(g)
    assert "the table" in text and "other objects" in text and "33.3% (2 / 6)" in text and "25.0% (1 / 4)" in text


def test_empty_groups_have_no_shares():
    g = grasp_support_statistics([{"objects": [_obj([0], ["success"])]}])
    assert g["objects"]["objects"] == 0 and g["objects"]["graspable_share"] is None and g["objects"]["trial_success"] is None
    assert "n/a" in format_grasp_support(g)


def test_format_statistics_prints_the_support_table():
    stats = {
        "scenes": 1, "objects": 1, "top_layer": 1, "occluded": 0, "unlabelled_hidden": 0, "per_class": {"pen": 1},
        "top_layer_per_class": {"pen": 1}, "classes": ["pen"], "grasp_trials": 1, "grasp_successes": 1,
        "grasp_by_support": grasp_support_statistics([{"objects": [_obj([0], ["success"])]}]),
    }
    out = format_statistics(stats)
    assert "by what they rest on" in out and "100.0% (1 / 1)" in out
