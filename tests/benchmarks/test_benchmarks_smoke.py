"""Every benchmark runs at its ``--smoke`` size, so that none can rot unnoticed (issue #30).

Each ``benchmarks/*.py`` is imported and its ``main(["--smoke"])`` called in this process (torch
is imported once for all of them); a script listed in ``SUBPROCESS`` runs in a process of its
own instead. ``soak_resume.py``, ``bench_peers.py`` and ``bench_waypoints.py`` have their own
tests and are left out of the runs, not out of the rule: every ``benchmarks/*.py`` must accept
``--smoke`` (``test_every_benchmark_has_a_smoke_flag``), so a new one fails here until it has one.
Run alone with ``pytest tests/benchmarks/test_benchmarks_smoke.py -n 0 --durations=0``.
"""

from __future__ import annotations

import ast
import importlib
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

ROOT = Path(__file__).parents[2]
BENCHMARKS = ROOT / "benchmarks"
#: benchmarks with tests of their own (tests/benchmarks/test_soak.py, ...test_bench_peers.py,
#: tests/planners/test_waypoints.py)
OWN_TESTS = {"soak_resume", "bench_peers", "bench_waypoints"}
#: benchmarks that must run in a process of their own (thread counts or env vars set at import)
SUBPROCESS: set[str] = set()
#: benchmarks whose smoke run needs a package some dependency sets leave out (the Python 3.13
#: set has no ogbench: docs/ogbench.md)
NEEDS = {"calibrate_gcbc": "ogbench"}
ALL = sorted(p.stem for p in BENCHMARKS.glob("*.py"))
SMOKED = [name for name in ALL if name not in OWN_TESTS]


def _flags(path: Path) -> set[str]:
    """The option strings of the script's ``add_argument(...)`` calls."""
    return {
        a.value
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.Call)
        and isinstance(node.func, ast.Attribute)
        and node.func.attr == "add_argument"
        for a in node.args
        if isinstance(a, ast.Constant) and isinstance(a.value, str)
    }


def _has_smoke_flag(path: Path) -> bool:
    """Whether the script calls ``add_argument("--smoke", ...)``."""
    return "--smoke" in _flags(path)


@pytest.mark.parametrize("name", ALL)
def test_every_benchmark_has_a_smoke_flag(name):
    assert _has_smoke_flag(BENCHMARKS / f"{name}.py"), (
        f"benchmarks/{name}.py has no --smoke flag: give it one (tiny sizes, a few seconds) "
        "and a main(argv) that tests/benchmarks/test_benchmarks_smoke.py can call"
    )


@pytest.fixture
def restore_torch_state():
    """Benchmarks set torch's thread count and denormal flushing; put them back afterwards."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)
    torch.set_flush_denormal(False)


@pytest.mark.parametrize("name", SMOKED)
def test_benchmark_smoke(name, restore_torch_state, capsys, monkeypatch, tmp_path):
    if name in NEEDS:
        pytest.importorskip(NEEDS[name], reason=f"benchmarks/{name}.py --smoke needs {NEEDS[name]}")
    monkeypatch.chdir(tmp_path)  # anything a benchmark writes lands here
    if name in SUBPROCESS:
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(BENCHMARKS)])}
        out = subprocess.run(
            [sys.executable, str(BENCHMARKS / f"{name}.py"), "--smoke"],
            capture_output=True, text=True, env=env, timeout=300, check=False,
        )  # fmt: skip
        assert out.returncode == 0, out.stderr[-3000:]
        assert "|" in out.stdout, out.stdout[-3000:]
        return
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    module = importlib.import_module(name)
    assert module.main(["--smoke"]) == 0
    printed = capsys.readouterr().out
    assert "|" in printed or name == "bench_collection", printed[-3000:]  # a table was printed


def test_shell_scripts_call_existing_benchmarks_with_existing_flags():
    """compare_sets.sh and device_check.sh name Python benchmarks and flags that still exist."""
    calls = []
    for line in (BENCHMARKS / "compare_sets.sh").read_text().splitlines():
        m = re.match(r'\s+"(bench_\w+)\|(.*)"$', line)
        if m:
            calls.append((m.group(1), m.group(2)))
    device = (BENCHMARKS / "device_check.sh").read_text().replace("\\\n", " ")
    calls += re.findall(r"benchmarks/(\w+)\.py([^>\n]*)", device)
    assert len(calls) >= 6, calls
    for name, args in calls:
        path = BENCHMARKS / f"{name}.py"
        assert path.exists(), f"a shell script calls the missing benchmarks/{name}.py"
        missing = set(re.findall(r"(?<!\S)(--[\w-]+)", args)) - _flags(path)
        assert not missing, f"benchmarks/{name}.py has no {sorted(missing)}"
