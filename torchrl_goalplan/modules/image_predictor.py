"""Action-conditioned video prediction for MBOLD's image planning (deterministic, SAVP spirit).

MBOLD (Tian et al., "Model-Based Visual Planning with Self-Supervised Functional Distances",
ICLR 2021, https://arxiv.org/abs/2012.15373, Sec. 4 and appendix B) plans over frames predicted
by a deterministic action-conditioned video model from the SAVP family (Lee et al. 2018,
https://arxiv.org/abs/1804.01523), trained with the multi-step l2 loss of its Eq. 1
(:class:`~torchrl_goalplan.objectives.prediction.MultiStepPredictionLoss`).

:class:`ConvActionConditionedPredictor` keeps SAVP's main ingredients at a small size: a
convolutional encoder-decoder with skip connections, the action injected at the bottleneck,
a convolutional GRU carrying the motion state from frame to frame, and the next frame composed
from a generated image and the previous frame by a predicted per-pixel mask (SAVP / CDNA's
compositing, without the flow kernels). It rolls out autoregressively on its own predictions,
as the planner does. Deviations from SAVP: no variational latent (MBOLD uses the deterministic
variant), no kernel-based transformations, GRU instead of LSTM cells, one recurrent cell (at the
8x8 bottleneck) instead of one per scale.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

__all__ = ["ConvActionConditionedPredictor"]


class _ConvGRUCell(nn.Module):
    """Convolutional GRU: ``h' = (1 - z) * h + z * tanh(W [x, r * h])``."""

    def __init__(self, in_channels: int, hidden: int) -> None:
        super().__init__()
        self.gates = nn.Conv2d(in_channels + hidden, 2 * hidden, 3, padding=1)
        self.cand = nn.Conv2d(in_channels + hidden, hidden, 3, padding=1)

    def forward(self, x: Tensor, h: Tensor) -> Tensor:
        z, r = torch.sigmoid(self.gates(torch.cat([x, h], 1))).chunk(2, 1)
        c = torch.tanh(self.cand(torch.cat([x, r * h], 1)))
        return (1 - z) * h + z * c


class ConvActionConditionedPredictor(nn.Module):
    """Deterministic action-conditioned frame predictor: ``(frame, h actions) -> h frames``.

    One step, for a frame ``x_t`` (``[0, 1]``, CHW inside):

    1. encoder: ``len(filters)`` stride-2 convs (kernel 4, LeakyReLU 0.2) down to
       ``image_size / 2**len(filters)``;
    2. bottleneck: the action, through a linear layer, is added to every position of the last
       feature map; a conv GRU updates the recurrent state ``m_t`` from it;
    3. decoder: transposed convs back to full size, each followed by a concatenation with the
       encoder map of the same size (skip connections), then a 1x1 conv to ``C + 1`` channels:
       a generated image ``y`` (sigmoid) and a mask ``w`` (sigmoid);
    4. ``x_{t+1} = w * y + (1 - w) * x_t`` (compositing with the previous frame).

    The next step reads ``x_{t+1}``, the model's own prediction (planning-time rollouts).

    Args:
        action_dim: size of the action.

    Keyword Args:
        image_size: side of the square frames (divisible by ``2 ** len(filters)``). Default 64.
        channels: image channels. Default 3.
        filters: encoder widths (the decoder mirrors them). Default ``(32, 64, 128)``.

    Shapes:
        ``observation (*B, H, W, C)`` uint8 or float in ``[0, 255]`` (TorchRL's ``"pixels"``
        layout), ``actions (*B, h, A)`` ``-> (*B, h, H, W, C)`` float in ``[0, 255]``, so that
        the predictions go straight into the image critics of
        :mod:`torchrl_goalplan.modules.gc_networks` and the planners' costs.

    Examples:
        >>> import torch
        >>> model = ConvActionConditionedPredictor(4, image_size=16, filters=(4, 8))
        >>> frames = torch.randint(0, 256, (2, 16, 16, 3), dtype=torch.uint8)
        >>> pred = model(frames, torch.zeros(2, 5, 4))
        >>> pred.shape, bool(pred.min() >= 0), bool(pred.max() <= 255)
        (torch.Size([2, 5, 16, 16, 3]), True, True)
    """

    def __init__(
        self,
        action_dim: int,
        *,
        image_size: int = 64,
        channels: int = 3,
        filters: Sequence[int] = (32, 64, 128),
    ) -> None:
        super().__init__()
        filters = tuple(int(f) for f in filters)
        if action_dim < 1 or channels < 1 or not filters or min(filters) < 1:
            raise ValueError(
                f"need action_dim, channels >= 1 and positive filters, got {action_dim}, "
                f"{channels}, {filters}"
            )
        if image_size % (2 ** len(filters)):
            raise ValueError(
                f"image_size={image_size} is not divisible by 2**len(filters)={2 ** len(filters)}"
            )
        self.action_dim = int(action_dim)
        self.image_size = int(image_size)
        self.channels = int(channels)
        self.bottleneck_size = image_size // 2 ** len(filters)
        self.enc = nn.ModuleList()
        c = channels
        for f in filters:
            self.enc.append(
                nn.Sequential(nn.Conv2d(c, f, 4, stride=2, padding=1), nn.LeakyReLU(0.2))
            )
            c = f
        self.action_proj = nn.Linear(action_dim, c)
        self.cell = _ConvGRUCell(c, c)
        self.dec = nn.ModuleList()
        skips = [channels, *filters[:-1]]  # channels of the encoder maps, full size first
        d = c
        for skip, f in zip(reversed(skips), reversed((channels, *filters[:-1])), strict=True):
            out = max(f, 8)
            self.dec.append(
                nn.Sequential(nn.ConvTranspose2d(d, out, 4, stride=2, padding=1), nn.LeakyReLU(0.2))
            )
            d = out + skip
        self.head = nn.Conv2d(d, channels + 1, 1)

    def initial_state(self, batch: int, device=None, dtype=None) -> Tensor:
        """Zero recurrent state ``(batch, c, s, s)`` at the bottleneck."""
        c = self.action_proj.out_features
        s = self.bottleneck_size
        return torch.zeros(batch, c, s, s, device=device, dtype=dtype)

    def step(self, frame: Tensor, action: Tensor, state: Tensor) -> tuple[Tensor, Tensor]:
        """One prediction step on CHW frames in ``[0, 1]``.

        Args:
            frame: ``(N, C, H, W)`` current frame.
            action: ``(N, A)`` action.
            state: ``(N, c, s, s)`` recurrent state.

        Returns:
            ``(next_frame (N, C, H, W), next_state)``.
        """
        feats = [frame]
        x = frame
        for layer in self.enc:
            x = layer(x)
            feats.append(x)
        x = x + self.action_proj(action.to(x.dtype))[:, :, None, None]
        state = self.cell(x, state.to(x.dtype))
        x = state
        for layer, skip in zip(self.dec, reversed(feats[:-1]), strict=True):
            x = torch.cat([layer(x), skip.to(x.dtype)], 1)
        out = self.head(x)
        generated = torch.sigmoid(out[:, : self.channels])
        mask = torch.sigmoid(out[:, self.channels :])
        return mask * generated + (1 - mask) * frame.to(generated.dtype), state

    def forward(self, observation: Tensor, actions: Tensor) -> Tensor:
        """Predicts ``h`` frames autoregressively (MBOLD's ``f(s_t, a_{t:t+h-1})``).

        Args:
            observation: ``(*B, H, W, C)`` current frame, uint8 or float in ``[0, 255]``.
            actions: ``(*B, h, A)``.

        Returns:
            ``(*B, h, H, W, C)`` predicted frames, float in ``[0, 255]``; frame ``k`` depends on
            ``actions[..., :k + 1, :]`` only.
        """
        if observation.ndim < 3 or observation.shape[-3:] != (
            self.image_size,
            self.image_size,
            self.channels,
        ):
            raise ValueError(
                f"observation must be (*B, {self.image_size}, {self.image_size}, "
                f"{self.channels}), got {tuple(observation.shape)}"
            )
        batch = observation.shape[:-3]
        if actions.shape[:-2] != batch or actions.shape[-1] != self.action_dim:
            raise ValueError(
                f"actions must be (*B, h, {self.action_dim}) with B = {tuple(batch)}, got "
                f"{tuple(actions.shape)}"
            )
        n = batch.numel()
        h = actions.shape[-2]
        dtype = actions.dtype if actions.is_floating_point() else torch.get_default_dtype()
        frame = observation.reshape(n, *observation.shape[-3:]).permute(0, 3, 1, 2)
        frame = frame.to(dtype) / 255.0
        acts = actions.reshape(n, h, self.action_dim)
        state = self.initial_state(n, device=frame.device, dtype=frame.dtype)
        preds = []
        for k in range(h):
            frame, state = self.step(frame, acts[:, k], state)
            preds.append(frame)
        out = torch.stack(preds, 1).permute(0, 1, 3, 4, 2) * 255.0  # (n, h, H, W, C)
        return out.reshape(*batch, h, *out.shape[-3:])
