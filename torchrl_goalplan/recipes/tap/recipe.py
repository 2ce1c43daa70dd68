"""The ``tap`` recipe: the VQ-VAE, prior and BC schedule, and its evaluation."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from torchrl_goalplan.data import load_lerobot_dataset, read_sidecar
from torchrl_goalplan.data.collection.reward_tasks import make_reward_env
from torchrl_goalplan.modules.gc_actor import GCActor
from torchrl_goalplan.objectives.gcsl import GCSLLoss
from torchrl_goalplan.objectives.latent_prior import LatentPriorLoss
from torchrl_goalplan.objectives.vqvae import TrajectoryVQVAELoss
from torchrl_goalplan.recipes.common import adam
from torchrl_goalplan.recipes.engine import Recipe
from torchrl_goalplan.recipes.tap.config import TAPConfig
from torchrl_goalplan.recipes.tap.data import ChunkSampler, add_return_tokens, fit_statistics
from torchrl_goalplan.recipes.tap.evaluation import _return_row, rollout_returns
from torchrl_goalplan.recipes.tap.models import _clipped_step, build_tap_models, transformer_adamw
from torchrl_goalplan.recipes.tap.planning import make_tap_planner

__all__ = ["TAPRecipe"]


class TAPRecipe(Recipe):
    """TAP's VQ-VAE, prior and BC baseline, and the latent beam-search planner it evaluates.

    Args:
        cfg: the config.
    """

    name = "tap"
    config_cls = TAPConfig

    @property
    def dataset_path(self) -> Path:
        """The config's dataset folder (shared by the runs of one data setting)."""
        return self.cfg.dataset_path

    def build(self) -> None:
        """Load (or make) the dataset, then :meth:`setup`."""
        cfg = self.cfg
        root = cfg.dataset_path
        if not root.exists():  # in a subprocess: torch runs slower after MuJoCo (docs/tap.md)
            cmd = [
                sys.executable, "-m", "torchrl_goalplan.cli", "reward-data", "--env", cfg.task,
                "--root", str(root), "--sac-steps", str(cfg.sac_steps), "--init-random-steps",
                str(cfg.sac_init_random_steps), "--random-episodes", str(cfg.random_episodes),
                "--seed", str(cfg.data_seed),
            ]  # fmt: skip
            result = subprocess.run(cmd, capture_output=True, text=True)
            if result.returncode:
                raise RuntimeError(f"making the dataset failed ({' '.join(cmd)}):\n"
                                   f"{result.stderr[-2000:]}")  # fmt: skip
        if (read_sidecar(root) or {}).get("complete") is False:
            raise RuntimeError(f"{root} is an interrupted collection; remove it or pick another")
        self.setup(load_lerobot_dataset(root))

    def setup(self, data: TensorDict) -> None:
        """Tokens, statistics, the chunk sampler, models, losses and optimisers.

        Args:
            data: flat transitions of a reward task (``observation``, ``action``, ``episode``,
                ``step``, ``("next", "reward" / "terminated" / "observation")``).
        """
        cfg = self.cfg
        torch.set_flush_denormal(True)  # the transformers' tiny activations: ~10x slower otherwise
        add_return_tokens(data, cfg.discount, cfg.termination_penalty)
        reward = data["next", "reward"]
        ep_ids = data["episode"] - data["episode"].min()
        self.dataset_returns = torch.zeros(int(ep_ids.max()) + 1).index_add_(
            0, ep_ids, reward[:, 0]
        )
        self.stats = fit_statistics(
            {
                "obs": data["observation"],
                "act": data["action"],
                "rew": data["reward_tok"],
                "rtg": data["return_to_go"],
            }
        )
        obs_dim, act_dim = data["observation"].shape[-1], data["action"].shape[-1]
        self.sampler = ChunkSampler(data, cfg.horizon, self.stats)
        self.transitions = data.select("observation", "action")
        self.vqvae, self.prior = build_tap_models(obs_dim, act_dim, cfg)
        self.bc_actor = GCActor(obs_dim, 0, act_dim, num_cells=(cfg.bc_cells, cfg.bc_cells))
        self.bc_actor.fit_normalization(data["observation"])
        # networks before losses: a loss's .to() leaves the network's own buffers behind
        for net in (self.vqvae, self.prior, self.bc_actor):
            net.to(cfg.device)
        self.vq_loss = TrajectoryVQVAELoss(self.vqvae, action_weight=cfg.action_weight)
        self.prior_loss = LatentPriorLoss(self.prior, self.vqvae)
        self.bc_loss = GCSLLoss(self.bc_actor, goal_key=None)
        for module in (self.vq_loss, self.prior_loss, self.bc_loss):
            module.to(cfg.device)
        self.optimizers = {
            "vqvae": transformer_adamw(self.vqvae, cfg.lr, cfg.weight_decay),
            "prior": transformer_adamw(self.prior, cfg.lr, cfg.weight_decay),
            "bc": adam(self.bc_actor.parameters(), cfg.bc_lr),
        }
        self.modules = {"vqvae": self.vqvae, "prior": self.prior, "bc": self.bc_actor}

    def update(self, step: int) -> dict[str, torch.Tensor]:
        """One step of the phase ``step`` falls in (VQ-VAE, prior or BC)."""
        cfg = self.cfg
        prior_start, bc_start, _ = cfg.phases
        if step < prior_start:
            self.vqvae.train()
            with self._autocast():
                batch = self.draw(lambda: self.sampler.sample(cfg.batch_size))
                out = self.vq_loss(batch.to(cfg.device))
            recon = sum(v for k, v in out.items() if k.startswith("loss_reconstruction"))
            _clipped_step(self.optimizers["vqvae"], recon + out["loss_commitment"], self.vqvae)
            return {
                "vqvae/recon": recon.detach(),
                "vqvae/commit": out["loss_commitment"].detach(),
                "vqvae/usage": torch.as_tensor(out["codebook_usage"]).float(),
                "vqvae/perplexity": torch.as_tensor(out["codebook_perplexity"]).float(),
            }
        if step < bc_start:
            self.prior_loss.train()
            with self._autocast():
                batch = self.draw(lambda: self.sampler.sample(cfg.batch_size))
                out = self.prior_loss(batch.to(cfg.device))
            _clipped_step(self.optimizers["prior"], out["loss_prior"], self.prior)
            return {
                "prior/loss": out["loss_prior"].detach(),
                "prior/accuracy": torch.as_tensor(out["prior_accuracy"]).float(),
            }
        self.bc_actor.train()
        n = self.transitions.shape[0]
        idx = self.draw(lambda: torch.randint(0, n, (cfg.bc_batch_size,)))
        out = self.bc_loss(self.transitions[idx].to(cfg.device))
        opt = self.optimizers["bc"]
        opt.zero_grad(set_to_none=True)
        out["loss_actor"].backward()
        opt.step()
        return {"bc/loss": out["loss_actor"].detach()}

    def _autocast(self) -> torch.autocast:
        """bfloat16 autocast of the transformer updates when ``train_bf16`` (else a no-op)."""
        device_type = torch.device(self.cfg.device).type
        return torch.autocast(device_type, dtype=torch.bfloat16, enabled=self.cfg.train_bf16)

    def make_planner(self, method: str, low: torch.Tensor, high: torch.Tensor) -> Any:
        """The planner of one TAP method, as a policy on raw observations."""
        dtype = torch.bfloat16 if self.cfg.bf16 else None
        return make_tap_planner(
            method, self.vqvae, self.prior, self.stats, self.cfg, low, high, autocast_dtype=dtype
        )

    def evaluate(self) -> list[dict[str, Any]]:
        """Returns of every method (and of the dataset's episodes, for reference)."""
        cfg = self.cfg
        for m in (self.vqvae, self.prior, self.bc_actor):
            m.eval()
        env0 = make_reward_env(cfg.task)
        low, high = env0.action_spec.space.low, env0.action_spec.space.high
        env0.close()
        rows = [_return_row("dataset (all episodes)", self.dataset_returns.tolist())]
        for method in cfg.methods:
            policy = self.bc_actor if method == "BC" else self.make_planner(method, low, high)
            torch.manual_seed(cfg.eval_seed)
            res = rollout_returns(
                policy, cfg.task, cfg.eval_episodes, cfg.eval_max_steps, cfg.eval_seed
            )
            row = _return_row(method, res["returns"])
            row["mean_length"] = sum(res["lengths"]) / len(res["lengths"])
            row["decisions_per_s"] = res["decisions_per_s"]
            rows.append(row)
        return rows

    def results_table(self, rows: Sequence[dict[str, Any]]) -> str:
        """Rows of :meth:`evaluate` as a markdown table."""
        lines = [
            "| method | episodes | return | std | 95% interval |",
            "|---|---|---|---|---|",
        ]
        for r in rows:
            lines.append(
                f"| {r['method']} | {r['episodes']} | {r['mean_return']:.1f} | "
                f"{r['return_std']:.1f} | "
                f"[{r['return_ci95_low']:.1f}, {r['return_ci95_high']:.1f}] |"
            )
        return "\n".join(lines)
