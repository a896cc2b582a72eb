"""How the TTNPB is trained: :class:`TrainConfig`, stored in every model file next to the network's config.

It lives apart from :mod:`ttnpb.model.training` so that loading a model (:mod:`ttnpb.model.checkpoint`)
does not import the training code; the choices behind its defaults are explained there.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from ttnpb.config import check_field_types, check_positive, check_seed, check_value, from_dict, load_yaml
from ttnpb.model.mlp_kernels import MLP_KERNELS
from ttnpb.model.network import NetworkConfig
from ttnpb.sensor.layout import AXIS_NAMES, valid_axes

# the most torch threads a training may ask for: this machine's cores, and at least 256 so that a model file
# written on a large machine still loads on a small one (100000 failed in OpenMP with an ImportError)
MAX_THREADS = max(256, os.cpu_count() or 1)
PB_SECOND_MOMENTS = ("element", "row")  # TrainConfig.pb_second_moment's values
LR_SCHEDULES = ("plateau", "cosine")  # TrainConfig.lr_schedule's values
# the values that describe how a model file or training checkpoint written before a field existed was
# trained (where that differs from today's default): read in place of the default for a missing field
FIELDS_BEFORE_ADDED = {"summary_weight": 0.0, "summary_axes": "z", "lr_schedule": "plateau",
                       "weight_average": 0.0, "validation_warmup": None, "mlp_kernels": "aten"}


@dataclass(frozen=True)
class TrainConfig:
    """How the TTNPB is trained. Defaults: the ones used for the paper-scale set (10 trials x 1000 steps)."""

    network: NetworkConfig = field(default_factory=NetworkConfig)
    window: int = 32  # [steps] truncated-BPTT length: one Adam step per window
    segment: int = 32  # [steps] consecutive steps over which the LSTM state is carried (>= window)
    batch: int = 32  # segments per batch (from all trials, shuffled)
    epochs: int = 400  # maximum number of epochs (passes over every trial's training part)
    lr: float = 1e-3  # Adam learning rate of the weights
    pb_lr: float | None = 3e-3  # Adam learning rate of the PBs (None: the same as lr); see training
    # Adam's second moment for the PBs: "element" (torch's Adam, one per coordinate) or "row" (one per
    # trial's PB, the mean of its squared gradient: the step no longer depends on how PB space is
    # rotated); see training.RowSharedAdam
    pb_second_moment: str = "element"
    # decoupled weight decay (AdamW: each Adam step also scales a parameter by 1 - rate x decay) of the
    # weights and of the PBs; 0: none (the paper's training). A regulariser the PB-map ablation tests
    # (scripts/pb_map_ablation.py), not a default
    weight_decay: float = 0.0
    pb_weight_decay: float = 0.0
    validation_fraction: float = 0.2  # the last 20% of each trial is held out
    # [steps] of each trial's history just before its held-out part that warm the LSTM state up from zero
    # for validation (None: the whole training part, from the trial's start); see training.heldout_losses
    validation_warmup: int | None = 64
    patience: int = 25  # [epochs] early stop after this many epochs without improvement
    lr_decay_patience: int = 8  # [epochs] without improvement before the learning rates are scaled ...
    lr_decay_factor: float = 0.5  # ... by this factor (ReduceLROnPlateau on the validation loss; 1: off)
    # how the learning rates change over the epochs: "plateau" (the two fields above) or "cosine": a linear
    # warm-up over lr_warmup_epochs, then a cosine from lr (and pb_lr) down to lr_final_fraction of them
    # at epoch lr_cosine_epochs, constant after; the early stop is the same either way
    lr_schedule: str = "plateau"
    lr_warmup_epochs: int = 5  # [epochs] "cosine" only
    lr_cosine_epochs: int = 100  # [epochs] "cosine" only: where the rates reach their final value
    lr_final_fraction: float = 0.01  # "cosine" only: the final rates as a fraction of lr and pb_lr
    # decay per Adam step of an exponential moving average of the weights and PBs, which is what validation
    # scores and the model file keeps (0: off, the weights as trained); see training.WeightAverage
    weight_average: float = 0.0
    min_improvement: float = 1e-3  # relative decrease of the validation loss that counts as improvement
    grad_clip: float = 10.0  # max global gradient norm (weights and PBs)
    # weight of the summary term of the loss (the spatial modes of the predicted F, see summary_axes;
    # **choice**, see :mod:`ttnpb.model.training`); 0: the plain MSE of F
    summary_weight: float = 1.0
    # axes whose spatial modes (mean and the two first moments over the pad) the summary term holds:
    # "z" is the controlled summary alone, "xyz" (**choice**, see :mod:`ttnpb.model.training`) all three axes
    summary_axes: str = "xyz"
    seed: int = 0  # weight init and data order
    use_pb: bool = True  # False: the no-PB baseline (p fixed to 0 and not learned)
    num_threads: int = 2  # torch.set_num_threads during training; 0 leaves torch's setting
    checkpoint_interval: float = 20.0  # [s] least time between checkpoint writes (always at the end)
    # the kernels of the fully connected layers during training (ttnpb.model.mlp_kernels): "onednn" the
    # matmul with a fused tanh (faster; "aten" where this torch lacks it), "aten" nn.Linear and nn.Tanh;
    # the same function, other round-off
    mlp_kernels: str = "onednn"

    def __post_init__(self) -> None:
        check_field_types(self, "training")
        for name in ("window", "segment", "batch", "epochs", "lr", "grad_clip"):
            check_positive(f"training.{name}", getattr(self, name))
        if self.pb_lr is not None:
            check_positive("training.pb_lr", self.pb_lr)
        check_value(self.segment >= self.window, "training.segment", self.segment,
                    f">= window ({self.window})")
        check_value(0.0 < self.validation_fraction < 1.0, "training.validation_fraction",
                    self.validation_fraction, "a fraction in (0, 1)")
        if self.validation_warmup is not None:
            check_value(self.validation_warmup >= 0, "training.validation_warmup", self.validation_warmup,
                        ">= 0 steps, or null for the whole training part")
        check_value(self.patience >= 1, "training.patience", self.patience, ">= 1")
        check_value(self.lr_decay_patience >= 0, "training.lr_decay_patience", self.lr_decay_patience, ">= 0")
        check_value(0.0 < self.lr_decay_factor <= 1.0, "training.lr_decay_factor", self.lr_decay_factor,
                    "a factor in (0, 1]")
        check_value(self.lr_schedule in LR_SCHEDULES, "training.lr_schedule", self.lr_schedule,
                    f"one of {LR_SCHEDULES}")
        check_value(self.lr_warmup_epochs >= 0, "training.lr_warmup_epochs", self.lr_warmup_epochs, ">= 0")
        check_value(self.lr_cosine_epochs > self.lr_warmup_epochs, "training.lr_cosine_epochs",
                    self.lr_cosine_epochs, f"> lr_warmup_epochs ({self.lr_warmup_epochs})")
        check_value(0.0 < self.lr_final_fraction <= 1.0, "training.lr_final_fraction", self.lr_final_fraction,
                    "a fraction in (0, 1]")
        check_value(self.pb_second_moment in PB_SECOND_MOMENTS, "training.pb_second_moment",
                    self.pb_second_moment, f"one of {PB_SECOND_MOMENTS}")
        for name in ("weight_decay", "pb_weight_decay"):
            check_value(getattr(self, name) >= 0, f"training.{name}", getattr(self, name), ">= 0")
        check_value(0.0 <= self.weight_average < 1.0, "training.weight_average", self.weight_average,
                    "a decay in [0, 1)")
        check_value(self.min_improvement >= 0, "training.min_improvement", self.min_improvement, ">= 0")
        check_value(self.summary_weight >= 0, "training.summary_weight", self.summary_weight, ">= 0")
        check_value(valid_axes(self.summary_axes), "training.summary_axes", self.summary_axes,
                    f"distinct letters of {AXIS_NAMES!r}, e.g. 'z' or 'xyz'")
        check_seed("training.seed", self.seed)
        check_value(0 <= self.num_threads <= MAX_THREADS, "training.num_threads", self.num_threads,
                    f"0 (torch's setting) to {MAX_THREADS} threads")
        check_value(self.mlp_kernels in MLP_KERNELS, "training.mlp_kernels", self.mlp_kernels,
                    f"one of {MLP_KERNELS}")
        check_value(self.checkpoint_interval >= 0, "training.checkpoint_interval", self.checkpoint_interval,
                    ">= 0")

    @classmethod
    def from_yaml(cls, path: str | Path) -> TrainConfig:
        """A TrainConfig from a YAML file of its fields (``network:`` nested); unknown keys fail."""
        return from_dict(cls, load_yaml(path), where=str(path))
