"""The TTNPB network: F_{t+1} = h(F_t, x_t, u_t, p).

Layers (unit counts of each layer's output, the first being the input):
{N_F+N_x+N_u+N_p, 300, 200, 100, 100 (LSTM), 100 (LSTM), 100, 200, 300, N_F}, i.e. FC in→300→200→100,
two LSTM layers of 100, FC 100→100→200→300→N_F; tanh after every FC but the last. Inputs and outputs are
normalised with statistics of the training data; the normaliser is part of the module (buffers), so it is
saved in every checkpoint and the network takes and returns raw sensor units.

``NetworkConfig.predict_change`` (default on, a choice): the N_F outputs of the last layer are the
normalised change F_{t+1} - F_t, added to F_t, because at 5 Hz F_{t+1} is close to F_t and a tanh network
learns the identity slowly (``docs/method.md``, The network).

Shapes: B batch, T time. forces (B, T, 72) [sensor unit], position (B, T, N_x) x_t, inputs (B, T, 3) u,
pb (B, 2) (one PB per sequence) or (B, T, 2). x_t is what ``NetworkConfig.position_features`` names, built
by :mod:`ttnpb.model.features` for every user of the model: "xyz" (N_x = 3, the hand position [mm], the
paper's and the default) or "xyz+orientation" (N_x = 5: then the pad's commanded roll and pitch [deg]).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import nn

from ttnpb.config import check_field_types, check_value
from ttnpb.model.features import POSITION_FEATURES
from ttnpb.model.mlp_kernels import kernels_in_effect, onednn_mlp_forward
from ttnpb.sensor.layout import N_FORCE, N_TAXELS

N_CONTROL_INPUTS = 3  # N_u: u = (τ_ref_roll, τ_ref_pitch, f_ref_z)

LSTMState = tuple[torch.Tensor, torch.Tensor]  # (h, c), each (n_lstm_layers, B, lstm_units)


@dataclass(frozen=True)
class NetworkConfig:
    n_force: int = 72  # N_F: 24 taxels x 3 axes
    # N_x: the width of x_t; None: the width ``position_features`` gives (a file or YAML naming both must
    # agree)
    n_position: int | None = None
    # what x_t holds (ttnpb.model.features): "xyz" the hand position [mm] (the paper's); "xyz+orientation"
    # also the pad's commanded roll and pitch [deg], the local shape on a curved sheet (docs/curved.md)
    position_features: str = "xyz"
    n_input: int = 3  # N_u: (τ_ref_roll, τ_ref_pitch, f_ref_z)
    n_pb: int = 2  # N_p: parametric bias
    encoder_units: tuple[int, ...] = (300, 200, 100)
    lstm_units: int = 100
    lstm_layers: int = 2
    decoder_units: tuple[int, ...] = (100, 200, 300)
    # **choice**: the last layer's N_F outputs are the change F_{t+1} - F_t (normalised by its own
    # statistics) added to F_t, rather than F_{t+1} itself; the layers are the paper's (docs/method.md)
    predict_change: bool = True

    def __post_init__(self) -> None:
        check_field_types(self, "network")
        check_value(self.position_features in POSITION_FEATURES, "network.position_features",
                    self.position_features, f"one of {tuple(POSITION_FEATURES)}")
        width = POSITION_FEATURES[self.position_features]
        if self.n_position is None:
            object.__setattr__(self, "n_position", width)
        check_value(self.n_position == width, "network.n_position", self.n_position,
                    f"{width}, the width of position_features {self.position_features!r}")
        for name in ("n_force", "n_position", "n_input", "n_pb", "lstm_units", "lstm_layers"):
            value = getattr(self, name)
            check_value(value >= 1, name, value, "an integer >= 1")  # an integer: check_field_types
        # the widths the data have: F is the sensor's (24 taxels x 3 axes), u the controller's 3 inputs;
        # any other width would fail at the first batch with a tensor size mismatch
        check_value(self.n_force == N_FORCE, "network.n_force", self.n_force,
                    f"{N_FORCE}, the sensor's {N_TAXELS} taxels x 3 axes")
        check_value(self.n_input == N_CONTROL_INPUTS, "network.n_input", self.n_input,
                    f"{N_CONTROL_INPUTS}, the width of u = (tau_ref_roll, tau_ref_pitch, f_ref_z)")
        # the PB space is read and drawn as a plane at least (the p = (p1, p2) the training prints, the
        # PB maps); a 3-D or wider PB is an ablation the code runs
        check_value(self.n_pb >= 2, "network.n_pb", self.n_pb, "an integer >= 2")
        # the LSTM reads the encoder's last layer: the encoder needs one (the decoder may have none)
        check_value(len(self.encoder_units) >= 1, "network.encoder_units", self.encoder_units,
                    "a list of at least one layer width")
        for name in ("encoder_units", "decoder_units"):
            for i, units in enumerate(getattr(self, name)):
                check_value(units >= 1, f"{name}[{i}]", units, "an integer >= 1")

    def with_position_features(self, position_features: str) -> NetworkConfig:
        """This config with x_t holding ``position_features`` (and N_x its width)."""
        return replace(self, position_features=position_features, n_position=None)

    @property
    def x_width(self) -> int:
        """N_x, the width of x_t (``n_position`` as resolved from ``position_features``)."""
        return POSITION_FEATURES[self.position_features]


class Normalizer(nn.Module):
    """Per-feature mean and std of F, x and u from the training data (buffers, saved with the model)."""

    def __init__(self, n_force: int = 72, n_position: int = 3, n_input: int = 3) -> None:
        super().__init__()
        for name, n in (("force", n_force), ("position", n_position), ("input", n_input),
                        ("change", n_force)):
            self.register_buffer(f"{name}_mean", torch.zeros(n))
            self.register_buffer(f"{name}_std", torch.ones(n))

    @torch.no_grad()
    def fit(self, forces: torch.Tensor, position: torch.Tensor, inputs: torch.Tensor, min_std: float = 1e-3,
            *, change: torch.Tensor | None = None) -> None:
        """Set the statistics from (N, 72), (N, 3), (N, 3) rows of training data and, optionally, (M, 72)
        one-step changes F_{t+1} - F_t (the output of a ``predict_change`` network)."""
        data = {"force": forces, "position": position, "input": inputs}
        if change is not None:
            data["change"] = change
        for name, values in data.items():
            getattr(self, f"{name}_mean").copy_(values.mean(0))
            getattr(self, f"{name}_std").copy_(values.std(0).clamp_min(min_std))

    def encode(self, name: str, value: torch.Tensor) -> torch.Tensor:
        return (value - getattr(self, f"{name}_mean")) / getattr(self, f"{name}_std")

    def decode(self, name: str, value: torch.Tensor) -> torch.Tensor:
        return value * getattr(self, f"{name}_std") + getattr(self, f"{name}_mean")


class MLP(nn.Sequential):
    """Fully connected layers, nn.Linear each optionally followed by nn.Tanh: an nn.Sequential (the same
    parameters and state-dict keys) whose forward runs on the kernels :func:`ttnpb.model.mlp_kernels.
    mlp_kernels` puts in effect: ATen's modules in turn, or oneDNN's fused linear and tanh (training's
    default; float32 only, other dtypes keep ATen's)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if kernels_in_effect() == "onednn" and x.dtype == torch.float32:
            return onednn_mlp_forward(self, x)
        return super().forward(x)


def _mlp(sizes: list[int], last_activation: bool) -> MLP:
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(n_in, n_out))
        if last_activation or i < len(sizes) - 2:
            layers.append(nn.Tanh())
    return MLP(*layers)


class TTNPB(nn.Module):
    def __init__(self, config: NetworkConfig | None = None) -> None:
        super().__init__()
        self.config = c = config or NetworkConfig()
        n_in = c.n_force + c.x_width + c.n_input + c.n_pb
        self.normalizer = Normalizer(c.n_force, c.x_width, c.n_input)
        self.encoder = _mlp([n_in, *c.encoder_units], last_activation=True)
        self.lstm = nn.LSTM(c.encoder_units[-1], c.lstm_units, num_layers=c.lstm_layers, batch_first=True)
        self.decoder = _mlp([c.lstm_units, *c.decoder_units, c.n_force], last_activation=False)

    def initial_state(self, batch: int) -> LSTMState:
        c = self.config
        zeros = torch.zeros(c.lstm_layers, batch, c.lstm_units, device=self.normalizer.force_mean.device)
        return zeros, zeros.clone()

    def hidden(
        self,
        forces: torch.Tensor,
        position: torch.Tensor,
        inputs: torch.Tensor,
        pb: torch.Tensor,
        state: LSTMState | None = None,
    ) -> tuple[torch.Tensor, LSTMState]:
        """The LSTM's output for every t of the sequence and its state after it, without the decoder:
        forces (B, T, 72), position (B, T, 3), inputs (B, T, 3), pb (B, 2) or (B, T, 2) ->
        ((B, T, lstm_units), LSTM state). What :meth:`forward` decodes; alone it advances the state
        over steps whose predictions are not needed (a warm-up)."""
        n = self.normalizer
        if pb.dim() == 2:
            pb = pb[:, None, :].expand(-1, forces.shape[1], -1)  # (B, T, 2)
        features = torch.cat(
            [n.encode("force", forces), n.encode("position", position), n.encode("input", inputs), pb], dim=-1
        )  # (B, T, n_in)
        return self.lstm(self.encoder(features), state)

    def forward(
        self,
        forces: torch.Tensor,
        position: torch.Tensor,
        inputs: torch.Tensor,
        pb: torch.Tensor,
        state: LSTMState | None = None,
    ) -> tuple[torch.Tensor, LSTMState]:
        """Predict F_{t+1} for every t of the sequence; returns ((B, T, 72) [sensor unit], LSTM state)."""
        n = self.normalizer
        hidden, state = self.hidden(forces, position, inputs, pb, state)  # (B, T, lstm_units)
        output = self.decoder(hidden)  # (B, T, 72) normalised
        if self.config.predict_change:
            return forces + n.decode("change", output), state
        return n.decode("force", output), state

    def rollout(
        self,
        forces: torch.Tensor,
        position: torch.Tensor,
        inputs: torch.Tensor,
        pb: torch.Tensor,
        state: LSTMState | None = None,
    ) -> tuple[torch.Tensor, LSTMState]:
        """Roll the model out H steps on its own predictions (the paper's h_expand).

        forces: (B, 72) F_t, the last measured forces; position: (B, H, 3) x for each step (held or
        planned); inputs: (B, H, 3) u_t..u_{t+H-1}; pb: (B, 2). Returns (B, H, 72) F_{t+1}..F_{t+H} and
        the LSTM state after the last step.

        This is the definition; the planner runs the same function faster with
        :class:`~ttnpb.model.folded.FoldedTTNPB`, which tests/test_folded.py proves equal to it.
        """
        predictions = []
        current = forces[:, None, :]  # (B, 1, 72)
        for k in range(inputs.shape[1]):
            current, state = self(current, position[:, k : k + 1], inputs[:, k : k + 1], pb, state)
            predictions.append(current)
        return torch.cat(predictions, dim=1), state
