"""Baseline predictors, with the TTNPB's prediction interface so that every comparison runs them alike.

:class:`Persistence` predicts that nothing changes, F_{t+1} = F_t: the error of a predictor that has
learned nothing about the dynamics. A model that does not beat it has not learned. It has the same
``forward``/``rollout``/``initial_state`` as :class:`~ttnpb.model.network.TTNPB` (the PB and the inputs are
accepted and ignored), so prediction tables, held-out losses and rollouts take it wherever they take a
network. The other baseline, the same network trained without PB, is a trained model itself
(``TrainConfig.use_pb = False``).
"""

from __future__ import annotations

import torch

from ttnpb.model.network import LSTMState


class Persistence(torch.nn.Module):
    """F_{t+1} = F_t, as a predictor with the TTNPB's interface. It has no state: ``initial_state`` and
    the returned state are empty tensors of the right batch size."""

    name = "persistence"

    def initial_state(self, batch: int) -> LSTMState:
        empty = torch.zeros(1, batch, 0)
        return empty, empty.clone()

    def forward(self, forces: torch.Tensor, position: torch.Tensor, inputs: torch.Tensor, pb: torch.Tensor,
                state: LSTMState | None = None) -> tuple[torch.Tensor, LSTMState]:
        """forces (B, T, 72) F_t -> (B, T, 72) the prediction of F_{t+1}: F_t itself."""
        return forces.clone(), self.initial_state(forces.shape[0])

    def rollout(self, forces: torch.Tensor, position: torch.Tensor, inputs: torch.Tensor, pb: torch.Tensor,
                state: LSTMState | None = None) -> tuple[torch.Tensor, LSTMState]:
        """forces (B, 72) F_t, inputs (B, H, 3) -> (B, H, 72): F_t for every step of the horizon."""
        horizon = inputs.shape[1]
        return forces[:, None, :].expand(-1, horizon, -1).clone(), self.initial_state(forces.shape[0])


PERSISTENCE = Persistence()
