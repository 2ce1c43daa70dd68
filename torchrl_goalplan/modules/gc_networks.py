"""Goal-conditioned critics Q(s, a, g) and deterministic actors pi(s, g) for MBOLD-style distances.

Two families, each a plain :class:`torch.nn.Module` taking tensors and a helper that wraps it in a
:class:`tensordict.nn.TensorDictModule` with declared keys:

* state inputs: MLPs over ``cat([observation, goal(, action)])``;
* image inputs: MBOLD's convolutional encoder over the current and goal images stacked on
  channels (Tian et al., ICLR 2021, arXiv 2012.15373, appendix A.1), then fully connected heads.

Every network accepts any number of leading batch dimensions (they are flattened internally, so
batch-norm and convolutions see ``(N, ...)``) and stores no device.

The critics here are single-headed, ``(..., 1)``: the twin critics of TD3 are obtained by
:class:`~torchrl_goalplan.objectives.GCDistanceLoss` (through TorchRL's ``TD3Loss`` machinery),
which stacks two independent parameter sets and evaluates both critics in one ``vmap`` call.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn

__all__ = [
    "GCConvEncoder",
    "GCImageActor",
    "GCImageQValue",
    "GCStateActor",
    "GCStateQValue",
    "make_gc_actor",
    "make_gc_qvalue",
]


def _fc_stack(
    in_dim: int, num_cells: Sequence[int], out_dim: int, *, batch_norm: bool
) -> nn.Sequential:
    """``Linear -> ReLU [-> BatchNorm1d]`` for each hidden width, then a final ``Linear``."""
    layers: list[nn.Module] = []
    d = in_dim
    for width in num_cells:
        layers += [nn.Linear(d, width), nn.ReLU()]
        if batch_norm:
            layers.append(nn.BatchNorm1d(width))
        d = width
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


def _flat(x: torch.Tensor, feature_dims: int) -> tuple[torch.Tensor, torch.Size]:
    """Flattens the leading batch dims: ``(*B, *F) -> (prod(B), *F)``; returns ``B`` too."""
    batch = x.shape[: x.ndim - feature_dims]
    return x.reshape(-1, *x.shape[x.ndim - feature_dims :]), batch


class GCStateQValue(nn.Module):
    """Goal-conditioned Q-function on flat states: ``Q(s, a, g) = MLP([s, g, a])``.

    Args:
        observation_dim: size of the observation vector ``s``.
        goal_dim: size of the goal vector ``g``.
        action_dim: size of the action ``a``.

    Keyword Args:
        num_cells: hidden widths. Default ``(256, 256)``.
        batch_norm: add ``BatchNorm1d`` after each hidden ReLU. Default ``False``.

    Shapes:
        ``observation (*B, obs_dim)``, ``goal (*B, goal_dim)``, ``action (*B, action_dim)``
        ``-> (*B, 1)``.

    Examples:
        >>> import torch
        >>> q = GCStateQValue(3, 2, 4, num_cells=(8,))
        >>> q(torch.zeros(5, 3), torch.zeros(5, 2), torch.zeros(5, 4)).shape
        torch.Size([5, 1])
    """

    default_in_keys: tuple[NestedKey, NestedKey] = ("observation", "desired_goal")

    def __init__(
        self,
        observation_dim: int,
        goal_dim: int,
        action_dim: int,
        *,
        num_cells: Sequence[int] = (256, 256),
        batch_norm: bool = False,
    ) -> None:
        super().__init__()
        self.mlp = _fc_stack(
            observation_dim + goal_dim + action_dim, num_cells, 1, batch_norm=batch_norm
        )

    def forward(
        self, observation: torch.Tensor, goal: torch.Tensor, action: torch.Tensor
    ) -> torch.Tensor:
        """Returns ``Q(s, a, g)`` of shape ``(*B, 1)``."""
        x, batch = _flat(torch.cat([observation, goal, action], -1), 1)
        return self.mlp(x).reshape(*batch, 1)


class GCStateActor(nn.Module):
    """Deterministic goal-conditioned actor on flat states: ``pi(s, g) = tanh(MLP([s, g]))``.

    Args:
        observation_dim: size of the observation vector ``s``.
        goal_dim: size of the goal vector ``g``.
        action_dim: size of the action; outputs lie in ``[-1, 1]``.

    Keyword Args:
        num_cells: hidden widths. Default ``(256, 256)``.
        batch_norm: add ``BatchNorm1d`` after each hidden ReLU. Default ``False``.

    Shapes:
        ``observation (*B, obs_dim)``, ``goal (*B, goal_dim)`` ``-> (*B, action_dim)``.

    Examples:
        >>> import torch
        >>> pi = GCStateActor(3, 2, 4, num_cells=(8,))
        >>> a = pi(torch.randn(5, 3), torch.randn(5, 2))
        >>> a.shape, bool(a.abs().max() <= 1)
        (torch.Size([5, 4]), True)
    """

    default_in_keys: tuple[NestedKey, NestedKey] = ("observation", "desired_goal")

    def __init__(
        self,
        observation_dim: int,
        goal_dim: int,
        action_dim: int,
        *,
        num_cells: Sequence[int] = (256, 256),
        batch_norm: bool = False,
    ) -> None:
        super().__init__()
        self.action_dim = action_dim
        self.mlp = _fc_stack(
            observation_dim + goal_dim, num_cells, action_dim, batch_norm=batch_norm
        )

    def forward(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Returns the action ``(*B, action_dim)`` in ``[-1, 1]``."""
        x, batch = _flat(torch.cat([observation, goal], -1), 1)
        return torch.tanh(self.mlp(x)).reshape(*batch, self.action_dim)


def _conv_out(size: int, kernel: int, stride: int, padding: int) -> int:
    return (size + 2 * padding - kernel) // stride + 1


class GCConvEncoder(nn.Module):
    """MBOLD's convolutional encoder over the current and goal images stacked on channels.

    Both images are uint8 HWC (TorchRL's ``"pixels"`` layout); they are converted to float in
    ``[0, 1]``, moved to CHW and concatenated to ``6`` channels, then go through 4 conv layers
    with ``[8, 16, 32, 64]`` filters, kernel 4, LeakyReLU(0.2) after each of the first three and
    batch-norm after the 2nd and 3rd LeakyReLU (the order of appendix A.1); the last conv has no
    activation. The output is flattened.

    Deviations: the paper gives stride 2 for all four layers and no padding; we use padding 1
    by default so that 64x64 maps to 32, 16, 8, 4 (``64 * 4 * 4 = 1024`` features). The original
    code (s-tian/mbold ``ConvEncoder``) uses stride 2, padding 1 for the first three layers and a
    stride-1, unpadded last layer (64x5x5 = 1600 features), and puts batch-norm before the
    LeakyReLU: pass ``strides=(2, 2, 2, 1), paddings=(1, 1, 1, 0)`` to get its shapes.

    Args:
        image_size: input height and width (square images). Default ``64``.

    Keyword Args:
        in_channels: channels of each image. Default ``3``.
        filters: filters of the 4 conv layers. Default ``(8, 16, 32, 64)``.
        kernel_size: conv kernel. Default ``4``.
        strides: conv strides. Default ``(2, 2, 2, 2)``.
        paddings: conv paddings. Default ``(1, 1, 1, 1)``.
        batch_norm_layers: 0-based indices of the conv layers followed by batch-norm (after their
            LeakyReLU). Default ``(1, 2)``.

    Shapes:
        ``pixels (*B, H, W, C)`` and ``goal_pixels (*B, H, W, C)`` uint8 (or float in
        ``[0, 255]``) ``-> (*B, output_dim)``.

    Examples:
        >>> import torch
        >>> enc = GCConvEncoder()
        >>> img = torch.zeros(2, 64, 64, 3, dtype=torch.uint8)
        >>> enc(img, img).shape, enc.output_dim
        (torch.Size([2, 1024]), 1024)
    """

    def __init__(
        self,
        image_size: int = 64,
        *,
        in_channels: int = 3,
        filters: Sequence[int] = (8, 16, 32, 64),
        kernel_size: int = 4,
        strides: Sequence[int] = (2, 2, 2, 2),
        paddings: Sequence[int] = (1, 1, 1, 1),
        batch_norm_layers: Sequence[int] = (1, 2),
    ) -> None:
        super().__init__()
        if not len(filters) == len(strides) == len(paddings):
            raise ValueError(
                f"filters, strides and paddings must have the same length, got {filters}, "
                f"{strides}, {paddings}"
            )
        layers: list[nn.Module] = []
        c, size = 2 * in_channels, image_size
        for i, (f, s, p) in enumerate(zip(filters, strides, paddings, strict=True)):
            layers.append(nn.Conv2d(c, f, kernel_size, stride=s, padding=p))
            if i < len(filters) - 1:
                layers.append(nn.LeakyReLU(0.2))
            if i in batch_norm_layers:
                layers.append(nn.BatchNorm2d(f))
            c, size = f, _conv_out(size, kernel_size, s, p)
        if size < 1:
            raise ValueError(f"image_size={image_size} is too small for this encoder")
        self.net = nn.Sequential(*layers)
        self.in_channels = in_channels
        self.output_dim = c * size * size

    def forward(self, pixels: torch.Tensor, goal_pixels: torch.Tensor) -> torch.Tensor:
        """Encodes an (image, goal image) pair into ``(*B, output_dim)`` features."""
        x = torch.cat([pixels, goal_pixels], -1)  # (*B, H, W, 2C)
        x, batch = _flat(x, 3)
        dtype = self.net[0].weight.dtype  # float32, or float64 for a .double() network
        x = x.permute(0, 3, 1, 2).to(dtype).div(255.0)  # (N, 2C, H, W) in [0, 1]
        return self.net(x).reshape(*batch, self.output_dim)


class GCImageQValue(nn.Module):
    """MBOLD's image critic ``Q(s, a, g)``: conv encoder, then a fully connected head.

    Following appendix A.1: the flattened encoder features go through ``num_layers`` fully
    connected layers of ``width`` units (6 of 128), the last one outputting the scalar Q; each
    intermediate layer is followed by a ReLU and a batch-norm. The paper does not say where the
    action enters; the original code concatenates it to the output of the first fully connected
    layer (``action_layer=1``, the default); ``action_layer=0`` concatenates it to the encoder
    features instead. Deviation: the original code also applies a ReLU to the final output
    (``Q >= 0``); we output an unconstrained value, as the paper describes.

    Args:
        action_dim: size of the action. Default ``4`` (MBOLD's Sawyer tasks).

    Keyword Args:
        encoder: a :class:`GCConvEncoder`; a default one (64x64) is built when ``None``.
        num_layers: number of linear layers in the head, output layer included. Default ``6``.
        width: hidden width. Default ``128``.
        action_layer: index of the linear layer whose input gets the action. Default ``1``.
        batch_norm: batch-norm after each intermediate ReLU. Default ``True``.

    Several actions per image pair: an ``action`` of shape ``(*B, K, action_dim)`` (one more
    dimension than the images' batch) gives ``(*B, K, 1)``, the Q-values of the ``K`` actions
    for each pair. The encoder and the head's layers before ``action_layer`` run once per
    pair, and only the layers from ``action_layer`` on run ``K`` times (the features are
    broadcast over the actions). Because the action enters after the encoder, this is exact:
    the values and gradients are those of ``K`` separate calls on the repeated images (batch
    norm sees the same batch statistics, as each pair is repeated ``K`` times either way; only
    the unbiased correction of the encoder's running variance uses ``n`` instead of ``K n``
    samples). :class:`~torchrl_goalplan.objectives.GCDistanceLoss` scores CQL's ``1 + N``
    actions this way (:attr:`scores_action_candidates`), which removes ``2 N`` of the ``2 N +
    10`` encoder passes of a distance update (twin critics, their targets and the actor).

    Shapes:
        ``pixels, goal_pixels (*B, 64, 64, 3)`` uint8, ``action (*B, action_dim)`` ``-> (*B, 1)``
        or ``action (*B, K, action_dim)`` ``-> (*B, K, 1)``.

    Examples:
        >>> import torch
        >>> q = GCImageQValue(4, num_layers=2, width=8).eval()
        >>> img = torch.zeros(2, 64, 64, 3, dtype=torch.uint8)
        >>> q(img, img, torch.zeros(2, 4)).shape
        torch.Size([2, 1])
        >>> actions = torch.rand(2, 11, 4) * 2 - 1  # 11 actions per image pair, one encoding
        >>> many = q(img, img, actions)
        >>> one_by_one = torch.stack([q(img, img, actions[:, k]) for k in range(11)], 1)
        >>> many.shape, torch.allclose(many, one_by_one, atol=1e-6)
        (torch.Size([2, 11, 1]), True)
    """

    default_in_keys: tuple[NestedKey, NestedKey] = ("pixels", "goal_pixels")
    #: ``forward`` accepts ``(*B, K, action_dim)`` actions and encodes each image pair once.
    scores_action_candidates: bool = True

    def __init__(
        self,
        action_dim: int = 4,
        *,
        encoder: GCConvEncoder | None = None,
        num_layers: int = 6,
        width: int = 128,
        action_layer: int = 1,
        batch_norm: bool = True,
    ) -> None:
        super().__init__()
        if not 0 <= action_layer < num_layers:
            raise ValueError(f"action_layer={action_layer} must be in [0, num_layers={num_layers})")
        self.encoder = encoder if encoder is not None else GCConvEncoder()
        self.action_layer = action_layer
        self.layers = nn.ModuleList()
        d = self.encoder.output_dim
        for i in range(num_layers):
            d_in = d + (action_dim if i == action_layer else 0)
            last = i == num_layers - 1
            d_out = 1 if last else width
            block: list[nn.Module] = [nn.Linear(d_in, d_out)]
            if not last:
                block.append(nn.ReLU())
                if batch_norm:
                    block.append(nn.BatchNorm1d(d_out))
            self.layers.append(nn.Sequential(*block))
            d = d_out

    def forward(
        self, pixels: torch.Tensor, goal_pixels: torch.Tensor, action: torch.Tensor
    ) -> torch.Tensor:
        """Returns ``Q(s, a, g)``: ``(*B, 1)``, or ``(*B, K, 1)`` for ``(*B, K, A)`` actions."""
        batch = pixels.shape[:-3]
        extra = action.ndim - len(batch) - 1
        if extra not in (0, 1) or action.shape[: len(batch)] != batch:
            raise ValueError(
                f"action must be (*B, action_dim) or (*B, K, action_dim) with B = "
                f"{tuple(batch)} (the images' batch), got {tuple(action.shape)}"
            )
        x = self.encoder(pixels, goal_pixels).reshape(batch.numel(), -1)  # once per pair
        for layer in self.layers[: self.action_layer]:
            x = layer(x)
        if extra:  # broadcast the pair's features over its K actions
            k = action.shape[-2]
            x = x.unsqueeze(1).expand(x.shape[0], k, x.shape[1]).reshape(-1, x.shape[1])
        a = action.reshape(-1, action.shape[-1])
        x = torch.cat([x, a.to(x.dtype)], -1)
        for layer in self.layers[self.action_layer :]:
            x = layer(x)
        return x.reshape(*action.shape[:-1], 1)


class GCImageActor(nn.Module):
    """MBOLD's image actor ``pi(s, g)``: conv encoder, fully connected layers, tanh.

    Following appendix A.1: ``num_layers`` linear layers (10) of ``width`` units (128) with ReLU
    and batch-norm in between, the last one outputting ``action_dim`` values squashed by tanh to
    ``[-1, 1]``. Deviation: we count the output layer among the 10; the original code has 12
    linear layers (one input layer, 10 hidden, one output) and no batch-norm between them.

    Args:
        action_dim: size of the action. Default ``4``.

    Keyword Args:
        encoder: a :class:`GCConvEncoder`; a default one (64x64) is built when ``None``.
        num_layers: linear layers, output layer included. Default ``10``.
        width: hidden width. Default ``128``.
        batch_norm: batch-norm after each intermediate ReLU. Default ``True``.

    Shapes:
        ``pixels, goal_pixels (*B, 64, 64, 3)`` uint8 ``-> (*B, action_dim)``.

    Examples:
        >>> import torch
        >>> pi = GCImageActor(4, num_layers=2, width=8)
        >>> img = torch.zeros(2, 64, 64, 3, dtype=torch.uint8)
        >>> pi(img, img).shape
        torch.Size([2, 4])
    """

    default_in_keys: tuple[NestedKey, NestedKey] = ("pixels", "goal_pixels")

    def __init__(
        self,
        action_dim: int = 4,
        *,
        encoder: GCConvEncoder | None = None,
        num_layers: int = 10,
        width: int = 128,
        batch_norm: bool = True,
    ) -> None:
        super().__init__()
        if num_layers < 1:
            raise ValueError(f"num_layers must be >= 1, got {num_layers}")
        self.encoder = encoder if encoder is not None else GCConvEncoder()
        self.action_dim = action_dim
        self.mlp = _fc_stack(
            self.encoder.output_dim, [width] * (num_layers - 1), action_dim, batch_norm=batch_norm
        )

    def forward(self, pixels: torch.Tensor, goal_pixels: torch.Tensor) -> torch.Tensor:
        """Returns the action ``(*B, action_dim)`` in ``[-1, 1]``."""
        x = self.encoder(pixels, goal_pixels)
        x, batch = _flat(x, 1)
        return torch.tanh(self.mlp(x)).reshape(*batch, self.action_dim)


def make_gc_qvalue(
    net: GCStateQValue | GCImageQValue | nn.Module,
    *,
    observation_key: NestedKey | None = None,
    goal_key: NestedKey | None = None,
    action_key: NestedKey = "action",
    out_key: NestedKey = "state_action_value",
) -> TensorDictModule:
    """Wraps a goal-conditioned critic in a :class:`~tensordict.nn.TensorDictModule`.

    Args:
        net: a module called as ``net(observation, goal, action) -> (*B, 1)``.

    Keyword Args:
        observation_key: key of ``s``; default ``net.default_in_keys[0]`` (``"observation"`` for
            state networks, ``"pixels"`` for image networks).
        goal_key: key of ``g``; default ``net.default_in_keys[1]`` (``"desired_goal"`` or
            ``"goal_pixels"``).
        action_key: key of ``a``. Default ``"action"``.
        out_key: where Q is written. Default ``"state_action_value"`` (what TorchRL's TD3 reads).

    Returns:
        The module with ``in_keys = [observation_key, goal_key, action_key]``, ``out_keys =
        [out_key]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> q = make_gc_qvalue(GCStateQValue(3, 2, 4, num_cells=(8,)))
        >>> td = TensorDict(observation=torch.zeros(5, 3), desired_goal=torch.zeros(5, 2),
        ...                 action=torch.zeros(5, 4), batch_size=[5])
        >>> q(td)["state_action_value"].shape
        torch.Size([5, 1])
    """
    obs_key, g_key = _default_keys(net, observation_key, goal_key)
    return TensorDictModule(net, in_keys=[obs_key, g_key, action_key], out_keys=[out_key])


def make_gc_actor(
    net: GCStateActor | GCImageActor | nn.Module,
    *,
    observation_key: NestedKey | None = None,
    goal_key: NestedKey | None = None,
    out_key: NestedKey = "action",
) -> TensorDictModule:
    """Wraps a goal-conditioned deterministic actor in a :class:`~tensordict.nn.TensorDictModule`.

    Args:
        net: a module called as ``net(observation, goal) -> (*B, action_dim)``.

    Keyword Args:
        observation_key: key of ``s``; default ``net.default_in_keys[0]``.
        goal_key: key of ``g``; default ``net.default_in_keys[1]``.
        out_key: where the action is written. Default ``"action"``.

    Returns:
        The module with ``in_keys = [observation_key, goal_key]``, ``out_keys = [out_key]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> pi = make_gc_actor(GCStateActor(3, 2, 4, num_cells=(8,)))
        >>> td = TensorDict(observation=torch.zeros(5, 3), desired_goal=torch.zeros(5, 2),
        ...                 batch_size=[5])
        >>> pi(td)["action"].shape
        torch.Size([5, 4])
    """
    obs_key, g_key = _default_keys(net, observation_key, goal_key)
    return TensorDictModule(net, in_keys=[obs_key, g_key], out_keys=[out_key])


def _default_keys(
    net: nn.Module, observation_key: NestedKey | None, goal_key: NestedKey | None
) -> tuple[NestedKey, NestedKey]:
    defaults = getattr(net, "default_in_keys", ("observation", "desired_goal"))
    return (
        defaults[0] if observation_key is None else observation_key,
        defaults[1] if goal_key is None else goal_key,
    )
