"""``benchmarks/calibrate_gcbc.py``: its statistics and table, on result files written here.

The script's ``--smoke`` run (our side, tiny) is part of ``test_benchmarks_smoke.py``, which
picks every ``benchmarks/*.py`` up by itself; this file checks what it makes of both sides'
result files without training anything.
"""

import importlib.util
import json
import math
from pathlib import Path

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "calibrate_gcbc.py"


def _load():
    spec = importlib.util.spec_from_file_location("calibrate_gcbc", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _write_ours(run_dir: Path, per_task: list[int], wall: float = 100.0) -> None:
    run_dir.mkdir(parents=True)
    (run_dir / "config.yaml").write_text("seed: 0\n")
    row = {
        "method": "gcbc",
        "successes": sum(per_task),
        "episodes": 50 * len(per_task),
        "eval_seconds": 30.0,
        "per_task": {str(i + 1): [k, 50] for i, k in enumerate(per_task)},
    }
    (run_dir / "results.json").write_text(json.dumps([row]))
    (run_dir / "wall.json").write_text(json.dumps({"wall_s": wall}))


def _write_theirs(path: Path, per_task: list[int]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    d = {
        "successes": sum(per_task),
        "episodes": 50 * len(per_task),
        "per_task": {str(i + 1): [k, 50] for i, k in enumerate(per_task)},
        "train_s": 60.0,
        "eval_s": 40.0,
    }
    path.write_text(json.dumps(d))


def test_two_proportion_p_matches_the_normal_tail():
    mod = _load()
    assert mod.two_proportion_p(0, 250, 0, 250) == 1.0
    assert mod.two_proportion_p(25, 250, 25, 250) == 1.0
    # 30/100 against 10/100: pooled p 0.2, se sqrt(0.2 * 0.8 * 0.02) = 0.0566, z = 3.536
    assert math.isclose(
        mod.two_proportion_p(30, 100, 10, 100), math.erfc(3.5355 / 2**0.5), rel_tol=1e-3
    )
    assert mod.two_proportion_p(30, 100, 10, 100) == mod.two_proportion_p(10, 100, 30, 100)


def test_table_reads_both_sides_and_pools_the_seeds(tmp_path):
    mod = _load()
    _write_ours(tmp_path / "ours" / "seed0", [10, 5, 0, 0, 1])
    _write_theirs(tmp_path / "theirs" / "seed0.json", [12, 4, 0, 1, 0])
    _write_ours(tmp_path / "ours" / "seed1", [50, 50, 50, 50, 50])
    _write_theirs(tmp_path / "theirs" / "seed1.json", [0, 0, 0, 0, 0])
    results = {
        s: {
            "ours": mod.read_ours(tmp_path / "ours" / f"seed{s}"),
            "theirs": mod.read_theirs(tmp_path / "theirs" / f"seed{s}.json"),
        }
        for s in (0, 1)
    }
    assert results[0]["ours"]["train_s"] == 70.0  # wall 100 - eval 30
    lines = mod.table(results).splitlines()
    assert len(lines) == 6  # header, rule, 2 seeds, pooled, mean over seeds
    seed0, seed1, pooled, means = lines[2], lines[3], lines[4], lines[5]
    assert "16/250 = 6.4%" in seed0 and "17/250 = 6.8%" in seed0
    assert "10 / 5 / 0 / 0 / 1" in seed0 and "12 / 4 / 0 / 1 / 0" in seed0
    assert "| yes |" in seed0
    assert "| **no** |" in seed1 and "| 0.000 |" in seed1
    assert pooled.startswith("| pooled") and "266/500" in pooled and "17/500" in pooled
    assert "60 / 55 / 50 / 50 / 51" in pooled
    assert "53.2 ± 66.2% (2 seeds)" in means and "3.4 ± 4.8% (2 seeds)" in means


def test_a_missing_side_is_not_run(tmp_path):
    mod = _load()
    _write_ours(tmp_path / "ours" / "seed0", [1, 0, 0, 0, 0])
    assert mod.read_theirs(tmp_path / "theirs" / "seed0.json") is None
    row = mod.table({0: {"ours": mod.read_ours(tmp_path / "ours" / "seed0"), "theirs": None}})
    assert "not run" in row.splitlines()[2]


def test_seed_level_tests_match_scipy_and_exact_counts():
    mod = _load()
    a, b = [54.4, 43.2, 68.4], [44.0, 28.8, 53.6]
    t, df = mod.welch_t(a, b)
    assert math.isclose(t, 1.28658, rel_tol=1e-4)  # scipy.stats.ttest_ind(..., equal_var=False)
    assert math.isclose(df, 3.99963, rel_tol=1e-4)
    # 3 vs 3 with ours above in every split's extreme: 1 of 20 relabelings one-sided
    assert mod.rank_sum_p([4.0, 5.0, 6.0], [1.0, 2.0, 3.0]) == (0.05, 0.1)
    assert mod.rank_sum_p(a, b) == (0.2, 0.4)
    assert mod.permutation_p([1.0, 1.0], [1.0, 1.0]) == 1.0
    assert mod.permutation_p(a, b) == 0.4


def test_report_adds_the_seed_level_line(tmp_path):
    mod = _load()
    results = {}
    for seed, (ours, theirs) in enumerate([([50, 40], [40, 30]), ([30, 20], [35, 25])]):
        _write_ours(tmp_path / "ours" / f"seed{seed}", ours)
        _write_theirs(tmp_path / "theirs" / f"seed{seed}.json", theirs)
        results[seed] = {
            "ours": mod.read_ours(tmp_path / "ours" / f"seed{seed}"),
            "theirs": mod.read_theirs(tmp_path / "theirs" / f"seed{seed}.json"),
        }
    line = mod.seed_tests(results)
    assert "2 seeds ours, 2 OGBench" in line and "ours higher in 1 of 2 seeds" in line
    assert mod.seed_tests({0: results[0]}) is None


def test_compare_rules_reads_our_two_goal_rules_side_by_side(tmp_path, capsys):
    """``--goal-rule ogbench`` runs go to OUT/ours-ogbench-rule; ``--compare-rules`` pairs them."""
    mod = _load()
    args = mod.parse_args(["--out-dir", str(tmp_path), "--goal-rule", "ogbench", "--seeds", "0"])
    assert mod.ours_dir(args) == tmp_path / "ours-ogbench-rule"
    assert mod.ours_dir(args, "future") == tmp_path / "ours"
    cmd = mod.ours_command(args, 0, tmp_path / "x")
    assert cmd[-2:] == ["--goal-rule", "ogbench"]
    plain = mod.parse_args(["--out-dir", str(tmp_path)])
    assert "--goal-rule" not in mod.ours_command(plain, 0, tmp_path / "x")
    for seed, (a, b) in enumerate([([30] * 5, [10] * 5), ([40] * 5, [20] * 5)]):
        _write_ours(tmp_path / "ours" / f"seed{seed}", a)
        _write_ours(tmp_path / "ours-ogbench-rule" / f"seed{seed}", b)
    argv = ["--out-dir", str(tmp_path), "--seeds", "0", "1", "--report-only", "--compare-rules"]
    assert mod.main(argv) == 0
    text = (tmp_path / "rules.md").read_text()
    assert "FutureUniformGoals: successes" in text and "OGBench's rule: successes" in text
    assert "150/250 = 60.0%" in text and "50/250 = 20.0%" in text
    assert "FutureUniformGoals higher in 2 of 2 seeds" in text
    assert "+40.0 points, exact sign-flip p = 0.500" in text  # 2 of the 4 sign patterns
    assert text.split("\n\n", 1)[1] in capsys.readouterr().out
