"""Train / eval mode for the networks a TorchRL loss runs functionally.

:meth:`~torchrl.objectives.LossModule.convert_to_functional` keeps each converted network in
the loss's ``__dict__``, outside ``_modules``, so that its parameters are listed once (as
``<name>_params``). A side effect is that ``loss.train(mode)`` / ``loss.eval()`` never reach
those networks: after ``loss.eval()`` a BatchNorm critic still normalises with the batch's
statistics (so a value depends on what else is in the batch) and, because the running
statistics are buffers of ``<name>_params``, an evaluation call even overwrites the trained
running mean and variance. Dropout stays on, and a network whose ``forward`` reads
``self.training`` (e.g. :class:`~torchrl_goalplan.modules.GCActorNet`'s eval-mode clamp) keeps
its training behaviour. :class:`FunctionalModeMixin` makes the mode reach them.
"""

from __future__ import annotations

from typing import TypeVar

from torch import nn

_Self = TypeVar("_Self", bound=nn.Module)


class FunctionalModeMixin:
    """Makes ``train(mode)`` / ``eval()`` reach the networks of ``convert_to_functional``.

    Put it before :class:`~torchrl.objectives.LossModule` (or its subclass) in the bases.
    Every network registered by ``convert_to_functional`` (their names are the keys of
    TorchRL's ``_has_update_associated``) is set to the loss's mode, after the loss's own
    children. The networks are shared objects: a policy that runs ``loss.actor_network``
    under ``loss.actor_network_params`` sees the same mode.

    Examples:
        >>> from torchrl_goalplan.modules import GCImageActor, GCImageQValue
        >>> from torchrl_goalplan.modules import make_gc_actor, make_gc_qvalue
        >>> from torchrl_goalplan.objectives import GCDistanceLoss
        >>> loss = GCDistanceLoss(
        ...     make_gc_actor(GCImageActor(4, num_layers=2, width=8)),
        ...     make_gc_qvalue(GCImageQValue(4, num_layers=2, width=8)),
        ... ).eval()
        >>> loss.qvalue_network.training, loss.actor_network.training
        (False, False)
    """

    def train(self: _Self, mode: bool = True) -> _Self:
        """Sets the loss, its children and its functional networks to ``mode``.

        Args:
            mode: ``True`` for training, ``False`` for evaluation.

        Returns:
            ``self``.
        """
        super().train(mode)  # type: ignore[misc]
        for name in getattr(self, "_has_update_associated", {}):
            network = self.__dict__.get(name)
            if isinstance(network, nn.Module):
                network.train(mode)
        return self
