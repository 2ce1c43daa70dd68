"""Fixtures shared by every test directory: the device the converted tests run on.

A test that takes ``device`` runs once on the CPU and once on CUDA; the CUDA case carries the
``cuda`` marker (``pytest -m cuda`` selects it, ``-m "not cuda"`` leaves it out) and is skipped
where no CUDA device is available. The CPU case runs exactly the code the test ran before it
was parametrised, so its numbers do not change.

On CUDA, float32 matmuls and convolutions run in full precision (no TF32) for the duration of
the test, so that comparisons with CPU references or hand computations hold at the tolerances
of the ``tol`` fixture (``rtol = atol = 1e-4``, for the summation order of cuBLAS / cuDNN
kernels). Exact comparisons stay exact for integer / index outputs and for comparisons of two
results computed on the same device with the same kernels.

Under pytest-xdist (the default ``-n 2`` of ``pyproject.toml``), each worker runs torch with
``cpu_count // workers`` threads, so that the workers do not oversubscribe the cores, and the
slowest test files are collected first: with ``--dist loadfile`` each file runs on one worker,
in collection order, so a slow file collected last would run alone at the end.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator

import pytest
import torch
from tensordict import TensorDictBase

#: the slowest test files, slowest first (one-worker timings of 2026-12-20, 70-230 s each); the
#: other files keep their order after them. A stale entry only costs time, never a test.
SLOW_FILES = (
    "tests/recipes/test_mbold.py",
    "tests/recipes/test_distributed.py",
    "tests/data/test_collect.py",
    "tests/recipes/test_goplan.py",
    "tests/envs/test_make_env.py",
    "tests/examples/test_examples.py",
    "tests/recipes/test_engine.py",
    "tests/recipes/test_crossbreed.py",
    "tests/envs/test_test_goals.py",
    "tests/recipes/test_cli.py",
    "tests/recipes/test_tap.py",
    "tests/envs/test_ogbench.py",
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Slowest files first, each file's tests in their own order (module fixtures unchanged)."""
    rank = {name: k for k, name in enumerate(SLOW_FILES)}
    root = config.rootpath

    def key(item: pytest.Item) -> int:
        try:
            rel = item.path.relative_to(root).as_posix()
        except ValueError:
            return len(rank)
        return rank.get(rel, len(rank))

    items.sort(key=key)  # stable: the order within a file and among the others is kept


def pytest_configure(config: pytest.Config) -> None:
    """One share of the cores per xdist worker (nothing changes without xdist)."""
    workers = os.environ.get("PYTEST_XDIST_WORKER_COUNT")
    if workers:
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // int(workers)))


CUDA = pytest.param(
    "cuda",
    marks=[
        pytest.mark.cuda,
        pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device"),
    ],
)


@pytest.fixture(params=["cpu", CUDA])
def device(request: pytest.FixtureRequest) -> Iterator[str]:
    """``"cpu"``, then ``"cuda"`` (skipped without a CUDA device)."""
    if request.param != "cuda":
        yield request.param
        return
    matmul, cudnn = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    try:
        yield request.param
    finally:
        torch.backends.cuda.matmul.allow_tf32 = matmul
        torch.backends.cudnn.allow_tf32 = cudnn


@pytest.fixture
def tol(device: str) -> dict[str, float]:
    """Extra ``torch.testing.assert_close`` tolerances: none on the CPU, 1e-4 on CUDA."""
    return {} if torch.device(device).type == "cpu" else {"rtol": 1e-4, "atol": 1e-4}


@pytest.fixture
def on_device(device: str) -> Callable[..., None]:
    """A checker: every tensor (every leaf of every TensorDict) passed lives on ``device``."""
    kind = torch.device(device).type

    def check(*values: torch.Tensor | TensorDictBase) -> None:
        for value in values:
            leaves = (
                list(value.values(True, True)) if isinstance(value, TensorDictBase) else [value]
            )
            assert leaves, "nothing to check"
            for leaf in leaves:
                assert leaf.device.type == kind, f"on {leaf.device}, expected {kind}"

    return check
