"""Clutter-removal figures from hand-made round records."""
from cpn_eval.eval_metrics import by_count, summarize, table


def _a(ok, reason=None):
    return {"success": ok, "reason": "success" if ok else reason}


ROUNDS = [
    {"num_objects": 5, "objects": 5, "removed": 4, "end": "two_failures",
     "attempts": [_a(True), _a(True), _a(False, "slipped"), _a(True), _a(True), _a(False, "collision"),
                  _a(False, "joint_limit")]},
    {"num_objects": 5, "objects": 4, "removed": 4, "end": "cleared", "attempts": [_a(True)] * 4},
    {"num_objects": 10, "objects": 10, "removed": 2, "end": "no_grasp",
     "attempts": [_a(True), _a(False, "slipped"), _a(True)]},
]


def test_summary_pools_over_rounds():
    s = summarize(ROUNDS)
    assert (s["attempts"], s["successes"], s["objects"], s["removed"], s["rounds"]) == (14, 10, 19, 10, 3)
    assert s["gsr"] == round(10 / 14, 4) and s["dr"] == round(10 / 19, 4)
    assert s["gsr_without_joint_limit"] == round(10 / 13, 4)
    assert s["failures"] == {"collision": 1, "joint_limit": 1, "slipped": 2}
    assert s["ends"] == {"cleared": 1, "no_grasp": 1, "two_failures": 1}
    assert s["no_grasp_rounds"] == 1 and s["no_grasp_share"] == round(1 / 3, 4)


def test_by_count_and_table():
    by = by_count(ROUNDS)
    assert list(by) == ["5", "10"]
    assert by["5"]["attempts"] == 11 and by["5"]["dr"] == round(8 / 9, 4)
    assert by["10"]["gsr"] == round(2 / 3, 4)
    lines = table(summarize(ROUNDS), by)
    assert len(lines) == 4 and lines[-1].split()[:3] == ["all", "3", "14"]


def test_empty_rounds_give_no_ratio():
    s = summarize([{"num_objects": 5, "objects": 5, "removed": 0, "end": "no_grasp", "attempts": []}])
    assert s["gsr"] is None and s["dr"] == 0.0 and s["no_grasp_rounds"] == 1
