"""``diagnostics/gcbc_shared_init.py`` (issue #32): OGBench's goal rule and the Flax-array copy.

The script's runs need OGBench's trace (a JAX venv); these check its pieces on made-up arrays.
"""

import importlib.util
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_goalplan.modules.gc_actor import GCActor
from torchrl_goalplan.recipes.gcbc import TanhGELU

SCRIPT = Path(__file__).resolve().parents[2] / "diagnostics" / "gcbc_shared_init.py"


def _load():
    spec = importlib.util.spec_from_file_location("gcbc_shared_init", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_ogbench_rule_draws_rows_and_goals_as_the_compact_layout_gives_them():
    mod = _load()
    # two trajectories of 6 states (5 transitions each), as export_ogbench_dataset writes them
    terminals = np.array([0, 0, 0, 0, 0, 1] * 2, dtype=np.float32)
    rows, goals = mod.OGBenchRule(terminals, seed=0).sample(20_000)
    pos, goal_pos = rows % 6, goals % 6
    assert set(pos.tolist()) == {0, 1, 2, 3, 4}  # every transition, never the final state
    assert (rows // 6 == goals // 6).all()  # the same trajectory
    assert (goal_pos <= 4).all()  # the final state s_5 is never a goal: T' = s_4
    last = pos == 4
    assert (goals[last] == rows[last]).all()  # the last transition's goal is its own state
    assert (goal_pos[~last] > pos[~last]).all()
    # the end points at half weight: from s_0, goals s_1..s_4 as 1/6, 1/3, 1/3, 1/6
    first = np.bincount(goal_pos[pos == 0], minlength=5)[1:] / (pos == 0).sum()
    assert np.allclose(first, [1 / 6, 1 / 3, 1 / 3, 1 / 6], atol=0.03)


def test_flax_arrays_load_into_our_actor_and_match_the_numpy_forward():
    mod = _load()
    rng = np.random.default_rng(0)
    dims = [(4, 16), (16, 16), (16, 16), (16, 2)]
    arrays = {}
    for name, (i, o) in zip(mod.FLAX_LAYERS, dims, strict=True):
        arrays[f"init/{name}/kernel"] = rng.normal(size=(i, o)).astype(np.float32) / np.sqrt(i)
        arrays[f"init/{name}/bias"] = rng.normal(size=o).astype(np.float32) * 0.1
    actor = GCActor(
        2, 2, 2, num_cells=(16, 16, 16), activation_class=TanhGELU, squash=False, init="xavier"
    )
    mod.load_flax_actor(actor, arrays, "init")
    assert all(v["max_abs_diff"] == 0 for v in mod.param_diffs(actor, arrays, "init").values())
    x = rng.normal(size=(64, 4)).astype(np.float32)
    td = TensorDict(
        {"observation": torch.as_tensor(x[:, :2]), "desired_goal": torch.as_tensor(x[:, 2:])}, [64]
    )
    with torch.no_grad():
        mine = actor.eval()(td)["action"].numpy()
    assert np.abs(mine - mod.numpy_actor(arrays, "init", x)).max() < 1e-5
