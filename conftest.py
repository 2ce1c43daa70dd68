"""Pytest configuration shared by the doctests in torchrl_goalplan/ and the tests in tests/."""

import numpy as np
import pytest
import torch
from _pytest.doctest import DoctestItem


@pytest.fixture(autouse=True)
def _seed_doctests(request: pytest.FixtureRequest) -> None:
    """Seed torch and NumPy before every doctest, so an example reads the same numbers in any order.

    Under ``pytest-xdist`` the doctests of one module run after whatever else their worker ran, so
    an unseeded ``torch.randn`` in an example draws different numbers from run to run.
    """
    if isinstance(request.node, DoctestItem):
        torch.manual_seed(0)
        np.random.seed(0)
