"""Clutter-removal figures from hand-made round records."""
import numpy as np
import pytest

from cpn_eval.eval_metrics import by_count, paired_difference, summarize, table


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


def _round(index, wins, losses, removed=None, objects=5):
    return {"index": index, "num_objects": objects, "objects": objects,
            "removed": wins if removed is None else removed, "end": "cleared",
            "attempts": [_a(True)] * wins + [_a(False, "slipped")] * losses}


def test_paired_difference_of_identical_rounds_is_exactly_zero():
    rounds = [_round(i, 3 + i % 3, i % 2) for i in range(20)]
    d = paired_difference(rounds, rounds)
    assert d["rounds"] == 20 and d["gsr_diff"] == 0.0 and d["gsr_diff_95"] == [0.0, 0.0]
    assert type(d["gsr_diff"]) is float and type(d["gsr_diff_95"][0]) is float  # plain JSON numbers
    assert d["dr_diff"] == 0.0 and d["dr_diff_95"] == [0.0, 0.0]


def test_paired_difference_pools_like_summarize_and_pairs_by_index():
    rng = np.random.default_rng(1)
    a = [_round(i, int(rng.integers(3, 6)), int(rng.integers(0, 2))) for i in range(30)]
    b = [_round(i, int(rng.integers(1, 5)), int(rng.integers(1, 4))) for i in range(30)]
    d = paired_difference(a, b)
    sa, sb = summarize(a), summarize(b)
    assert abs(d["gsr_diff"] - (sa["gsr"] - sb["gsr"])) < 2e-4 and abs(d["dr_diff"] - (sa["dr"] - sb["dr"])) < 2e-4
    lo, hi = d["gsr_diff_95"]
    assert 0 < lo < d["gsr_diff"] < hi  # a clearly better side: the interval holds the estimate and not 0
    # order does not matter, and rounds only one side holds are left out
    extra = [_round(100, 0, 5)]
    assert paired_difference(a[::-1] + extra, b) == d
    assert paired_difference(a, b[:10])["rounds"] == 10


def test_paired_interval_narrows_with_more_rounds_and_holds_zero_for_noise():
    rng = np.random.default_rng(2)
    a = [_round(i, int(rng.integers(2, 6)), int(rng.integers(0, 3))) for i in range(40)]
    b = [_round(i, int(rng.integers(2, 6)), int(rng.integers(0, 3))) for i in range(40)]  # same law: noise only
    d = paired_difference(a, b)
    assert d["gsr_diff_95"][0] < 0 < d["gsr_diff_95"][1]
    # the same rounds four times over: the interval about halves (1 / sqrt(4))
    a4 = [dict(r, index=r["index"] + 40 * k) for k in range(4) for r in a]
    b4 = [dict(r, index=r["index"] + 40 * k) for k in range(4) for r in b]
    d4 = paired_difference(a4, b4)
    width, width4 = (d["gsr_diff_95"][1] - d["gsr_diff_95"][0]), (d4["gsr_diff_95"][1] - d4["gsr_diff_95"][0])
    assert abs(d4["gsr_diff"] - d["gsr_diff"]) < 1e-9 and 0.4 < width4 / width < 0.6


def test_paired_difference_without_attempts_or_common_rounds():
    empty = [{"index": 0, "num_objects": 5, "objects": 5, "removed": 0, "end": "no_grasp", "attempts": []}]
    d = paired_difference(empty, [_round(0, 3, 1)])
    assert d["gsr_diff"] is None and d["gsr_diff_95"] is None and d["dr_diff"] == -0.6
    d = paired_difference([_round(0, 3, 1)], [_round(1, 3, 1)])
    assert d["rounds"] == 0 and d["gsr_diff"] is None and d["dr_diff"] is None
    assert d["environments"] == {"same": 0, "different": 0, "unknown": 0}
    # records from before fingerprints pair as unknown
    assert paired_difference([_round(0, 3, 1)], [_round(0, 3, 1) | {"environment": "a" * 12}])["environments"] == \
        {"same": 0, "different": 0, "unknown": 1}


def test_pooled_seeds_pair_rounds_within_each_seed_only(tmp_path):
    """bench/bench_pooled.py: two seed folders whose rounds share indices pool into twice the rounds."""
    import importlib.util
    import json
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "bench_pooled", Path(__file__).resolve().parents[2] / "bench" / "bench_pooled.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    outs = []
    for seed, (wins, losses) in enumerate([(4, 0), (2, 2)]):  # seed 1's cpn rounds are worse
        out = tmp_path / f"seed{seed}"
        for cell, rounds in (("cpn", [_round(i, wins, losses) for i in range(3)]),
                             ("base", [_round(i, 3, 1) for i in range(3)])):
            folder = out / cell / "rounds"
            folder.mkdir(parents=True)
            for r in rounds:
                (folder / f"round_{r['index']:06d}.json").write_text(json.dumps(r))
        outs.append(out)
    a, b = bench.pooled(outs, "cpn"), bench.pooled(outs, "base")
    assert sorted(r["index"] for r in a) == [0, 1, 2, bench.OFFSET, bench.OFFSET + 1, bench.OFFSET + 2]
    d = paired_difference(a, b)
    assert d["rounds"] == 6 and abs(d["gsr_diff"] - (18 / 24 - 18 / 24)) < 1e-9  # 12/12 and 6/12 against 18/24
    assert paired_difference(bench.pooled(outs[:1], "cpn"), bench.pooled(outs[:1], "base"))["gsr_diff"] == 0.25


def test_pooled_baselines_from_other_folders(tmp_path, monkeypatch, capsys):
    """bench/bench_pooled.py --against-out: the same cell run with other settings, seed k against seed k."""
    import importlib.util
    import json
    import sys
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "bench_pooled", Path(__file__).resolve().parents[2] / "bench" / "bench_pooled.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    folders = {}
    for setting, per_seed in (("new", [(4, 0), (3, 1)]), ("old", [(2, 2), (3, 1)])):
        for seed, (wins, losses) in enumerate(per_seed):
            out = tmp_path / f"{setting}{seed}"
            (out / "cpn" / "rounds").mkdir(parents=True)
            for i in range(3):  # the old setting's seed 1 was run on another machine
                r = _round(i, wins, losses) | {"environment": "b" * 12 if (setting, seed) == ("old", 1) else "a" * 12}
                (out / "cpn" / "rounds" / f"round_{i:06d}.json").write_text(json.dumps(r))
            folders[setting, seed] = out
    argv = ["bench_pooled.py", "--out", str(folders["new", 0]), "--out", str(folders["new", 1]),
            "--against-out", str(folders["old", 0]), "--against-out", str(folders["old", 1]),
            "--cell", "cpn", "--against", "cpn"]
    monkeypatch.setattr(sys, "argv", argv)
    bench.main()
    printed = capsys.readouterr()
    pair = json.loads(printed.out)["pairs"][0]
    # new: 12/12 and 9/12; old: 6/12 and 9/12 -> GSR 21/24 against 15/24
    assert pair["rounds"] == 6 and abs(pair["gsr_diff"] - 6 / 24) < 1e-9
    assert pair["environments"] == {"same": 3, "different": 3, "unknown": 0}
    assert "warning: 3 of the 6 paired rounds of cpn and cpn were made in different environments" in printed.err
    monkeypatch.setattr(sys, "argv", argv[:5] + ["--cell", "cpn", "--against", "cpn"])
    bench.main()  # without --against-out the cell meets itself
    printed = capsys.readouterr()
    pair = json.loads(printed.out)["pairs"][0]
    assert pair["gsr_diff"] == 0 and pair["environments"]["same"] == 6 and "warning" not in printed.err
    monkeypatch.setattr(sys, "argv", argv[:7] + ["--cell", "cpn", "--against", "cpn"])
    with pytest.raises(SystemExit):
        bench.main()  # two --out folders, one --against-out
