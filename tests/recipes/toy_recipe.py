"""A small real recipe for the engine tests: GCSL on a synthetic goal-reaching dataset."""

from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage

from torchrl_goalplan.data import FutureUniformGoals, GoalRelabelReplayBuffer
from torchrl_goalplan.modules.gc_actor import GCActor
from torchrl_goalplan.objectives import GCSLLoss
from torchrl_goalplan.recipes import Recipe, TrainConfig


def point_dataset(episodes=20, steps=10, seed=0):
    """A 2-d point moved by its actions: observation = achieved goal = position."""
    g = torch.Generator().manual_seed(seed)
    act = torch.rand(episodes, steps, 2, generator=g) * 2 - 1
    pos = torch.cat([torch.zeros(episodes, 1, 2), 0.1 * act.cumsum(1)], 1)
    n = episodes * steps
    done = torch.zeros(episodes, steps, 1, dtype=torch.bool)
    done[:, -1] = True
    flat = {
        "observation": pos[:, :-1].reshape(n, 2),
        "achieved_goal": pos[:, :-1].reshape(n, 2),
        "desired_goal": torch.zeros(n, 2),
        "action": act.reshape(n, 2),
        "episode": torch.arange(episodes).repeat_interleave(steps),
        ("next", "observation"): pos[:, 1:].reshape(n, 2),
        ("next", "achieved_goal"): pos[:, 1:].reshape(n, 2),
        ("next", "reward"): torch.zeros(n, 1),
        ("next", "done"): done.reshape(n, 1),
    }
    return TensorDict(flat, [n])


@dataclass
class ToyConfig(TrainConfig):
    lr: float = 1e-3
    "Adam learning rate."
    batch_size: int = 32
    "Relabelled transitions per update."
    nan_at: int = -1
    "Make this step's loss NaN (the non-finite tests); -1: never."

    presets = {"quick": {"steps": 30}}


class ToyRecipe(Recipe):
    """GCSL on a 2-d point dataset (engine tests)."""

    name = "toy"
    config_cls = ToyConfig

    def build(self):
        data = point_dataset()
        self.actor = GCActor(2, 2, 2, num_cells=(16, 16))
        self.loss = GCSLLoss(self.actor)
        self.buffer = GoalRelabelReplayBuffer(
            {FutureUniformGoals(): 1.0},
            storage=LazyTensorStorage(data.shape[0]),
            batch_size=self.cfg.batch_size,
        )
        self.buffer.extend(data)
        self.modules = {"actor": self.actor}
        self.optimizers = {"actor": torch.optim.Adam(self.actor.parameters(), lr=self.cfg.lr)}

    def update(self, step):
        out = self.loss(self.buffer.sample())
        loss = out["loss_actor"]
        if step == self.cfg.nan_at:
            loss = loss * float("nan")
        self.optimizers["actor"].zero_grad()
        loss.backward()
        self.optimizers["actor"].step()
        return {"loss_actor": loss.detach(), "step_parity": torch.tensor(step % 2.0)}


if __name__ == "__main__":  # the kill / signal tests: RUN_DIR STEPS [LOG_EVERY CHECKPOINT_EVERY]
    import sys

    from torchrl_goalplan.recipes import train
    from torchrl_goalplan.runs import Preempted

    log_every, ckpt_every = (int(a) for a in (sys.argv[3:5] if len(sys.argv) > 4 else (1, 10)))
    cfg = ToyConfig(
        run_dir=sys.argv[1],
        steps=int(sys.argv[2]),
        log_every=log_every,
        checkpoint_every=ckpt_every,
    )
    try:
        train(ToyRecipe(cfg), progress=False)
    except Preempted as err:
        print(err, file=sys.stderr)
        sys.exit(err.exit_code)
