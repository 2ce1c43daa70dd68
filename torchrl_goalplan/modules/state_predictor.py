r"""Action-conditioned multi-step state predictor for planning (MBOLD's predictive model, states).

MBOLD (Tian et al., ICLR 2021, https://arxiv.org/abs/2012.15373, Sec. 4, Eq. 1) plans with an
action-conditioned model ``f(s_t, a_{t:t+h-1}) = (s_{t+1}, ..., s_{t+h})``; the paper's is a
convolutional video predictor. On flat states, :class:`ResidualStatePredictor` rolls a residual
MLP forward autoregressively,

.. math::

    \hat s_{t+k+1} = \hat s_{t+k} + \sigma_\Delta \odot
        f_\theta\big((\hat s_{t+k} - \mu_s) / \sigma_s,\ a_{t+k}\big),
    \qquad \hat s_t = s_t,

with optional dataset statistics (:meth:`ResidualStatePredictor.fit_normalization`): the input
state is standardised with ``(mu_s, sigma_s)`` and the network's output is scaled by the std of
the one-step residual ``sigma_delta`` (so that the network works in unit scale whatever the
state's). It satisfies the :class:`~torchrl_goalplan.planners.PredictiveModel` protocol of
:class:`~torchrl_goalplan.planners.GoalConditionedCEMPlanner`: ``model(obs (M, D), actions
(M, h, A)) -> (M, h, D)``, prediction ``k`` depending on ``actions[:, :k + 1]`` only.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from torchrl_goalplan.modules.input_norm import Standardize, load_legacy_keys

__all__ = ["ResidualStatePredictor"]


class ResidualStatePredictor(nn.Module):
    """Residual MLP ``s' = s + f(s, a)`` rolled over ``h`` actions: a multi-step state predictor.

    Args:
        observation_dim: size ``D`` of the flat observation.
        action_dim: size ``A`` of the action.

    Keyword Args:
        num_cells: hidden widths of ``f``. Default ``(256, 256)``.
        activation: activation class between the hidden layers. Default :class:`torch.nn.ReLU`.
        difference_indices: optional ``(i, j)`` index lists of equal length; ``s[i] - s[j]``
            (standardised) is fed to ``f`` as extra inputs. For frame-stacked observations
            (Meta-World's carries the previous frame in ``obs[18:36]``) this hands the network
            the velocity, which the standardised positions hide (their std across episodes is
            ~50x a step's displacement). Default ``None``.

    Statistics (:class:`~torchrl_goalplan.modules.input_norm.Standardize`, saved in the
    ``state_dict``): ``observation_norm`` (input standardisation, default the identity),
    ``difference_norm`` (of the difference features) and ``delta_norm`` (its ``scale`` is the
    output scale of ``f``, default 1); set them from data with :meth:`fit_normalization`.
    Checkpoints with the former buffer names (``obs_loc``, ``delta_scale``, ...) still load.
    The last layer of ``f`` starts at zero, so that an untrained
    model predicts ``s' = s``.

    Shapes:
        ``observation (*B, D)``, ``actions (*B, h, A)`` ``-> (*B, h, D)``; :meth:`step`:
        ``(*B, D)``, ``(*B, A)`` ``-> (*B, D)``.

    Examples:
        >>> import torch
        >>> model = ResidualStatePredictor(3, 2, num_cells=(16,))
        >>> obs, actions = torch.randn(5, 3), torch.rand(5, 4, 2) * 2 - 1
        >>> pred = model(obs, actions)
        >>> pred.shape
        torch.Size([5, 4, 3])
        >>> torch.allclose(pred[:, 0], model.step(obs, actions[:, 0]))
        True
        >>> data_obs = torch.randn(100, 3)
        >>> model.fit_normalization(data_obs, data_obs + 0.1 * torch.randn(100, 3))
        >>> model.observation_norm.scale.shape
        torch.Size([3])
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        *,
        num_cells: Sequence[int] = (256, 256),
        activation: type[nn.Module] = nn.ReLU,
        difference_indices: tuple[Sequence[int], Sequence[int]] | None = None,
    ) -> None:
        super().__init__()
        if observation_dim < 1 or action_dim < 1:
            raise ValueError(
                f"observation_dim and action_dim must be >= 1, got {observation_dim}, {action_dim}"
            )
        self.observation_dim = int(observation_dim)
        self.action_dim = int(action_dim)
        if difference_indices is not None:
            first, second = (torch.as_tensor(list(x), dtype=torch.long) for x in difference_indices)
            if first.shape != second.shape or first.numel() == 0:
                raise ValueError("difference_indices needs two non-empty lists of equal length")
            if max(int(first.max()), int(second.max())) >= observation_dim:
                raise ValueError("difference_indices out of range of the observation")
        else:
            first = second = torch.zeros(0, dtype=torch.long)
        self.register_buffer("diff_first", first, persistent=False)
        self.register_buffer("diff_second", second, persistent=False)
        num_diff = first.numel()
        layers: list[nn.Module] = []
        width = observation_dim + num_diff + action_dim
        for cells in num_cells:
            layers += [nn.Linear(width, cells), activation()]
            width = cells
        last = nn.Linear(width, observation_dim)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        layers.append(last)
        self.net = nn.Sequential(*layers)
        self.observation_norm = Standardize(observation_dim, small_scale="one")
        self.difference_norm = Standardize(num_diff, small_scale="one")
        self.delta_norm = Standardize(observation_dim, small_scale="one")  # loc stays 0
        load_legacy_keys(self)

    @torch.no_grad()
    def fit_normalization(
        self, observation: Tensor, next_observation: Tensor | None = None, *, eps: float = 1e-6
    ) -> None:
        """Sets the normalisation buffers from dataset transitions.

        Dimensions whose std is below ``eps`` (constant entries, e.g. unused object slots) get
        scale 1, for the input, the difference features and the residual alike.

        Args:
            observation: ``(N, D)`` states ``s_t``.
            next_observation: ``(N, D)`` states ``s_{t+1}``; without it the residual's scale
                (``delta_norm.scale``) stays as it is (1 until fitted).

        Keyword Args:
            eps: std below which a dimension counts as constant (kept as the
                standardisers' ``eps``).
        """
        for norm in (self.observation_norm, self.difference_norm, self.delta_norm):
            norm.eps = float(eps)
        obs = observation.reshape(-1, self.observation_dim).to(self.observation_norm.loc)
        self.observation_norm.fit(obs, unbiased=True)
        if self.diff_first.numel():
            diff = obs[:, self.diff_first] - obs[:, self.diff_second]
            self.difference_norm.fit(diff, unbiased=True)
        if next_observation is not None:
            delta = next_observation.reshape(-1, self.observation_dim).to(obs) - obs
            self.delta_norm.fit(delta, unbiased=True, center=False)

    def step(self, observation: Tensor, action: Tensor) -> Tensor:
        """One step: ``s + delta_norm.scale * f(observation_norm(s), a)``.

        Args:
            observation: ``(*B, D)`` current state.
            action: ``(*B, A)`` action.

        Returns:
            ``(*B, D)`` predicted next state.
        """
        return observation + self.delta_norm.scale * self.net(self._features(observation, action))

    def _features(self, observation: Tensor, action: Tensor) -> Tensor:
        feats = [self.observation_norm(observation)]
        if self.diff_first.numel():
            diff = observation[..., self.diff_first] - observation[..., self.diff_second]
            feats.append(self.difference_norm(diff))
        return torch.cat([*feats, action], dim=-1)

    def forward(self, observation: Tensor, actions: Tensor) -> Tensor:
        """Predicts ``h`` future states autoregressively (MBOLD's ``f(s_t, a_{t:t+h-1})``).

        Args:
            observation: ``(*B, D)`` current state ``s_t``.
            actions: ``(*B, h, A)`` actions ``a_t .. a_{t+h-1}``.

        Returns:
            ``(*B, h, D)`` predictions ``s_{t+1} .. s_{t+h}``; entry ``k`` follows
            ``actions[..., :k + 1, :]`` only.

        With gradients off (planning), the rollout runs with the input standardisation, the
        difference features and the output scale folded into the first and last layers'
        weights (:meth:`_rollout_folded`): the same predictions up to float rounding at
        1.04x the bare matmuls, against 1.23x step by step
        (``benchmarks/bench_state_predictor.py``).
        """
        if actions.shape[:-2] != observation.shape[:-1]:
            raise ValueError(
                f"batch shapes differ: observation {tuple(observation.shape)}, actions "
                f"{tuple(actions.shape)} (expected (*B, D) and (*B, h, A))"
            )
        if not torch.is_grad_enabled() and self._foldable():
            return self._rollout_folded(observation, actions)
        state = observation
        preds = []
        for k in range(actions.shape[-2]):
            state = self.step(state, actions[..., k, :])
            preds.append(state)
        return torch.stack(preds, dim=-2)

    def _foldable(self) -> bool:
        layers = list(self.net)
        return len(layers) >= 3 and all(type(m) is nn.Linear for m in (layers[0], layers[-1]))

    def _rollout_folded(self, observation: Tensor, actions: Tensor) -> Tensor:
        """The rollout of :meth:`forward` with its affine pieces folded into the weights.

        Used when gradients are off (planning): the input standardisation and the difference
        features are linear in the state, so they fold into the first layer's weights and bias
        (``W [s; a] + c``), and the output scale folds into the last layer. Each step is then one
        ``cat``, one ``addmm`` per layer, the activations and the residual sum, instead of ~14
        kernels. Equal to the step-by-step rollout up to float rounding (tested to 1e-5).
        """
        layers = list(self.net)
        first, last, middle = layers[0], layers[-1], layers[1:-1]
        d, nd = self.observation_dim, self.diff_first.numel()
        w = first.weight
        w_obs = w[:, :d] / self.observation_norm.scale
        bias = first.bias - w_obs @ self.observation_norm.loc
        if nd:
            w_diff = w[:, d : d + nd] / self.difference_norm.scale
            w_obs = w_obs.index_add(1, self.diff_first, w_diff).index_add(
                1, self.diff_second, -w_diff
            )
            bias = bias - w_diff @ self.difference_norm.loc
        w_in_t = torch.cat([w_obs, w[:, d + nd :]], dim=1).t()
        w_out_t = (last.weight * self.delta_norm.scale[:, None]).t()
        b_out = last.bias * self.delta_norm.scale
        h = actions.shape[-2]
        batch = observation.shape[:-1]
        state = observation.reshape(-1, d)
        actions = actions.reshape(state.shape[0], h, self.action_dim)
        preds = []
        for k in range(h):
            x = torch.addmm(bias, torch.cat([state, actions[:, k]], dim=-1), w_in_t)
            for module in middle:
                x = module(x)
            state = state + torch.addmm(b_out, x, w_out_t)  # the sum stays in the state's dtype
            preds.append(state)
        return torch.stack(preds, dim=-2).view(*batch, h, d)
