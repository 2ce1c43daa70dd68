import json

import pytest

from torchrl_goalplan.cli import main
from torchrl_goalplan.recipes import RECIPES, GCBCConfig
from torchrl_goalplan.training import wilson_interval


def test_usage_and_recipe_listing(capsys):
    assert main([]) == 2
    assert main(["--help"]) == 0
    assert "train RECIPE" in capsys.readouterr().out
    assert main(["recipes"]) == 0
    out = capsys.readouterr().out
    for name, cls in RECIPES.items():
        assert name in out
        for preset in cls.config_cls.presets:
            assert preset in out


def test_train_help_lists_every_field(capsys):
    assert main(["train", "gcbc", "--help"]) == 0
    out = capsys.readouterr().out
    docs = GCBCConfig.field_docs()
    assert set(docs) == set(GCBCConfig.field_types())  # every field is documented
    for name, doc in docs.items():
        assert f"--{name.replace('_', '-')} " in out
        assert doc.split()[0] in out


@pytest.mark.parametrize(
    "argv, message",
    [
        (
            ["train", "nope"],
            "unknown recipe 'nope'; known recipes: ['gcbc', 'goplan', 'mbold', 'mbold-images', "
            "'tap', 'tap-goal']",
        ),
        (["train", "gcbc", "--preset", "fast"], "unknown preset 'fast'"),
        (["train", "gcbc", "--task", "Reach-v9"], "task:"),
        (["train", "gcbc", "--lrr", "1"], "no field 'lrr' (did you mean ['lr']?)"),
        (["eval", "/nonexistent/run"], "has no config.yaml"),
        (["aggregate", "/nonexistent/run"], "results.json is missing"),
        (["frobnicate"], "unknown command 'frobnicate'"),
    ],
)
def test_errors_are_named(capsys, argv, message):
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_gcbc_train_eval_aggregate_end_to_end(tmp_path, capsys):
    run = tmp_path / "run"
    argv = [
        "train", "gcbc", "--run-dir", str(run), "--task", "FetchReach-v4",
        "--num-episodes", "6", "--episode-steps", "10", "--steps", "40", "--log-every", "10",
        "--checkpoint-every", "20", "--batch-size", "64", "--cells", "32", "32",
        "--num-goals", "4", "--eval-envs", "2", "--policy-kwargs", "{}",
    ]  # fmt: skip
    # the first call stops half way, the second resumes and evaluates
    assert main([*argv, "--stop-after", "20"]) == 0
    assert "stopped at step 20 of 40" in capsys.readouterr().out
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "| gcbc |" in out
    rows = json.loads((run / "results.json").read_text())
    assert rows[0]["method"] == "gcbc" and rows[0]["episodes"] == 4
    assert 0 <= rows[0]["ci95_low"] <= rows[0]["success_rate"] <= rows[0]["ci95_high"] <= 1
    assert (run / "dataset" / "meta" / "info.json").is_file()
    assert sorted(p.name for p in (run / "checkpoints").iterdir())[-1] == "step_000000040.pt"
    # eval restores the checkpoint and the fixed test goals: the same result
    assert main(["eval", str(run)]) == 0
    again = json.loads((run / "results.json").read_text())
    assert again[0]["successes"] == rows[0]["successes"]
    assert again[0]["mean_final_distance"] == pytest.approx(rows[0]["mean_final_distance"])
    capsys.readouterr()
    assert main(["aggregate", str(run), str(run)]) == 0
    assert "| gcbc | 2 |" in capsys.readouterr().out
    # continued to more steps: trains on from 40, evaluates again, keeps step 40's results
    more = list(argv)
    more[more.index("--steps") + 1] = "60"
    assert main(more) == 0
    capsys.readouterr()
    assert sorted(p.name for p in (run / "checkpoints").iterdir())[-1] == "step_000000060.pt"
    kept = json.loads((run / "results_step000000040.json").read_text())
    assert kept[0]["successes"] == rows[0]["successes"]
    newest = json.loads((run / "results_step000000060.json").read_text())
    assert json.loads((run / "results.json").read_text()) == newest
    # an older kept checkpoint: evaluated again into its own step's file, results.json untouched
    (run / "results_step000000040.json").unlink()
    assert main(["eval", str(run), "--step", "40"]) == 0
    again_40 = json.loads((run / "results_step000000040.json").read_text())
    assert again_40[0]["successes"] == rows[0]["successes"]
    assert again_40[0]["mean_final_distance"] == pytest.approx(rows[0]["mean_final_distance"])
    assert json.loads((run / "results.json").read_text()) == newest
    # the same step evaluated again with another outcome: the former copy is kept, renamed
    former = '[{"method": "gcbc", "successes": -1}]\n'
    (run / "results_step000000040.json").write_text(former)
    (run / "results_step000000040.md").write_text("former table\n")
    assert main(["eval", str(run), "--step", "40"]) == 0
    assert (run / "results_step000000040.prev1.json").read_text() == former
    assert (run / "results_step000000040.prev1.md").read_text() == "former table\n"
    evaluated = json.loads((run / "results_step000000040.json").read_text())
    assert evaluated[0]["successes"] == again_40[0]["successes"]
    assert main(["eval", str(run), "--step", "40"]) == 0  # the same outcome: nothing renamed
    assert not (run / "results_step000000040.prev2.json").exists()
    (run / "results_step000000040.json").write_text("{not json")  # unreadable: kept as well
    assert main(["eval", str(run), "--step", "40"]) == 0
    assert (run / "results_step000000040.prev2.json").read_text() == "{not json"
    capsys.readouterr()
    assert main(["eval", str(run), "--step", "20"]) == 2  # pruned (keep_checkpoints=2)
    assert "no checkpoint of step 20; kept steps: [40, 60]" in capsys.readouterr().err
    assert main(["eval", str(run), "--step"]) == 2
    assert "usage: torchrl-goalplan eval RUN_DIR [--step N]" in capsys.readouterr().err
    # a config naming a dataset that is not there (a relative path read from another folder):
    # an error, never a new collection in its place
    config = run / "config.yaml"
    missing = tmp_path / "moved" / "dataset"
    config.write_text(config.read_text().replace("dataset_root: ''", f"dataset_root: {missing}"))
    assert main(["eval", str(run)]) == 2
    assert f"trained on the dataset {missing}, which is not there" in capsys.readouterr().err
    assert not missing.exists()


def test_aggregate_pools_successes_and_any_step_hits_with_wilson_intervals(tmp_path):
    """Cross-breed rows (with ``reached``) pool over runs; the interval is the pooled Wilson one."""
    from torchrl_goalplan.cli import aggregate
    from torchrl_goalplan.training import wilson_interval

    def row(method, successes, reached, episodes=25, ret=1.0):
        rate = successes / episodes
        return {"method": method, "successes": successes, "reached": reached,
                "episodes": episodes, "success_rate": rate, "mean_return": ret}  # fmt: skip

    for k, (s, r) in enumerate([(5, 9), (7, 12), (6, 10)]):
        run = tmp_path / f"x_s{k}"
        run.mkdir()
        rows = [row("MBOLD", s, r, ret=float(k)), row("GCBC", 1, 2)]
        del rows[1]["reached"]  # a method without the any-step count
        (run / "results.json").write_text(json.dumps(rows))
    table = aggregate(sorted(tmp_path.iterdir())).splitlines()
    assert "pooled reached, any step [Wilson 95%]" in table[0]
    cells = [c.strip() for c in table[2].split("|")[1:-1]]
    assert cells[:2] == ["MBOLD", "3"]
    lo, hi = wilson_interval(18, 75)
    assert cells[4] == f"24.0% (18/75) [{100 * lo:.1f}, {100 * hi:.1f}]"
    lo, hi = wilson_interval(31, 75)
    assert cells[5] == f"41.3% (31/75) [{100 * lo:.1f}, {100 * hi:.1f}]"
    assert cells[6] == "1.00" and cells[-1] == "0.00, 1.00, 2.00"
    gcbc = [c.strip() for c in table[3].split("|")[1:-1]]
    assert gcbc[4].startswith("4.0% (3/75)") and gcbc[5] == "-"
    assert len(gcbc) == len(cells) == len(table[1].split("|")) - 2


def test_eval_last_k_evaluates_each_kept_checkpoint_and_their_mean(tmp_path, capsys):
    run = tmp_path / "run"
    argv = [
        "train", "gcbc", "--run-dir", str(run), "--task", "FetchReach-v4",
        "--num-episodes", "6", "--episode-steps", "10", "--steps", "60", "--log-every", "10",
        "--checkpoint-every", "20", "--keep-checkpoints", "3", "--batch-size", "64",
        "--cells", "32", "32", "--num-goals", "4", "--eval-envs", "2", "--policy-kwargs", "{}",
    ]  # fmt: skip
    assert main(argv) == 0
    assert main(["eval", str(run), "--last", "3"]) == 0
    out = capsys.readouterr().out
    assert "mean over the last 3 kept checkpoints (steps [20, 40, 60])" in out
    (row,) = json.loads((run / "results_last3.json").read_text())
    assert row["method"] == "gcbc" and row["steps"] == [20, 40, 60]
    # each checkpoint's row is the one `eval --step N` gives for it (the newest: training's own)
    final = json.loads((run / "results.json").read_text())[0]
    for cell in row["per_checkpoint"]:
        if cell["step"] == 60:
            own = final
        else:
            (run / f"results_step{cell['step']:09d}.json").unlink()
            assert main(["eval", str(run), "--step", str(cell["step"])]) == 0
            own = json.loads((run / f"results_step{cell['step']:09d}.json").read_text())[0]
        assert cell["successes"] == own["successes"] and cell["episodes"] == 4
        assert cell["mean_final_distance"] == pytest.approx(own["mean_final_distance"])
    distances = [c["mean_final_distance"] for c in row["per_checkpoint"]]
    assert len(set(distances)) == 3  # three different checkpoints, not one three times
    counts = [c["successes"] for c in row["per_checkpoint"]]
    assert row["successes"] == sum(counts) and row["episodes"] == 12
    assert row["mean_success_rate"] == pytest.approx(sum(counts) / 12)
    assert (row["ci95_low"], row["ci95_high"]) == pytest.approx(wilson_interval(sum(counts), 12))
    assert (run / "results_last3.md").read_text().startswith("| method | step 20 | step 40 |")
    capsys.readouterr()
    assert main(["eval", str(run), "--last", "4"]) == 2  # 3 kept
    err = capsys.readouterr().err
    assert "keeps 3 checkpoint(s) (steps [20, 40, 60])" in err and "keep_checkpoints >= 4" in err
    assert main(["eval", str(run), "--last", "2", "--step", "40"]) == 2
    assert "give --step or --last, not both" in capsys.readouterr().err
    assert main(["eval", str(run), "--last", "0"]) == 2
    assert "--last must be >= 1" in capsys.readouterr().err
