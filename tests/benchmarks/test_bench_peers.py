"""``benchmarks/bench_peers.py --smoke``: our side of the peer benchmark runs in seconds."""

import importlib.util
import json
from pathlib import Path

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_peers.py"


def _load():
    spec = importlib.util.spec_from_file_location("bench_peers", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_smoke_times_every_row_of_ours_and_skips_the_reference(tmp_path, capsys):
    out = tmp_path / "peers.json"
    assert _load().main(["--smoke", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "reference rows skipped" in text
    assert "CPU: " in text and "load average" in text
    results = json.loads(out.read_text())["results"]
    assert [r["row"] for r in results] == [
        "gcbc", "gcbc_before", "distance", "value", "sampling", "sampling_plain", "bound",
    ]  # fmt: skip
    for r in results:
        assert r["theirs"] is None
        assert all(rate > 0 for rate in r["ours"]), r


def test_synthesized_data_are_ogbench_compact_episodes(tmp_path):
    import numpy as np

    path = tmp_path / "d.npz"
    _load().synthesize(path, episodes=3, steps=11)
    d = np.load(path)
    assert d["observations"].shape == (33, 2) and d["actions"].shape == (33, 2)
    assert d["terminals"].reshape(3, 11)[:, -1].all() and d["terminals"].sum() == 3
    assert (d["valids"] == 1 - d["terminals"]).all()
    assert np.abs(d["actions"]).max() <= 1
