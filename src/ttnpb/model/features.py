"""x_t, the network's position input, built the same way for every user of a model.

``NetworkConfig.position_features`` names what x_t holds (stored in the model file with the network's
config):

- ``"xyz"`` (default, the paper's): the pad centre from FK of the measured joint angles, (3,) [mm];
- ``"xyz+orientation"``: that, then the pad's *commanded* roll and pitch, (5,) [mm, mm, mm, deg, deg].
  On the flat sheet these are the tilt loop's θ_ref alone; on a curved sheet wiped along its fitted
  surface (:mod:`ttnpb.control.surface_path`) they also hold the tilt to the local normal, so the network
  is told the local shape rather than having to put it into the PB (docs/curved.md).

Which orientation belongs to step t: the one in effect while F_t is measured, i.e. the pose target sent
at step t-1. At control time that is the observation's ``pose_target`` (the last target sent); in a
recorded trial it is ``pose_targets[t-1]`` (``pose_targets[t]`` is the target sent *after* F_t, from u_t).
The start pose before step 0 is not recorded, so row 0 takes ``pose_targets[0]`` (the first step's target:
the start pose moved by one P-controller step). Both ways go through :func:`position_features`.

A part of ttnpb that cannot build x_t from orientation yet refuses such a model with
:func:`require_xyz`; a trial without a recorded commanded pose refuses it with a one-line
:class:`PositionFeatureError` naming the trial.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from ttnpb.errors import TTNPBError


class NetworkConfig(Protocol):
    """What this module reads of :class:`ttnpb.model.network.NetworkConfig` (not imported: this module
    imports no torch, so the command line can read POSITION_FEATURES from it, and the network imports it)."""

    position_features: str


# NetworkConfig.position_features' values and the width N_x of x_t each gives
POSITION_FEATURES = {"xyz": 3, "xyz+orientation": 5}
ORIENTATION = slice(3, 5)  # roll, pitch [deg] in a (5,) pose target x, y, z [mm], roll, pitch [deg]


class PositionFeatureError(TTNPBError, ValueError):
    """x_t cannot be built: the data lacks the commanded pose the model's position features need, or a
    part of ttnpb does not support the model's position features yet; the message says which and where."""


def _name(features: str | NetworkConfig) -> str:
    name = features if isinstance(features, str) else features.position_features
    if name not in POSITION_FEATURES:
        raise PositionFeatureError(f"position features {name!r}: expected one of {tuple(POSITION_FEATURES)}")
    return name


def uses_orientation(features: str | NetworkConfig) -> bool:
    """Whether x_t holds the commanded orientation (anything but "xyz")."""
    return _name(features) != "xyz"


def position_features(features: str | NetworkConfig, hand_position: np.ndarray,
                      pose_target: np.ndarray | None = None, *, where: str = "x_t",
                      dtype: type = np.float32) -> np.ndarray:
    """x_t from the hand position (..., 3) [mm] and the pose target in effect (..., 5) [mm, deg] (needed
    for "xyz+orientation"; see the module docstring for which one) -> (..., N_x) of ``dtype`` (float32,
    what training stores; the MPC asks for float64 and casts to its network's dtype)."""
    name = _name(features)
    hand_position = np.asarray(hand_position, dtype=dtype)
    if hand_position.shape[-1:] != (3,):
        raise PositionFeatureError(f"{where}: hand position has shape {hand_position.shape}, "
                                   "expected (..., 3)")
    if name == "xyz":
        return hand_position
    if pose_target is None:
        raise PositionFeatureError(f"{where}: position features {name!r} need the commanded pose "
                                   "(pose_targets), which is not recorded")
    pose_target = np.asarray(pose_target, dtype=dtype)
    if pose_target.shape != hand_position.shape[:-1] + (5,):
        raise PositionFeatureError(f"{where}: pose target has shape {pose_target.shape}, expected "
                                   f"{hand_position.shape[:-1] + (5,)}")
    orientation = pose_target[..., ORIENTATION]  # (..., 2) roll, pitch [deg]
    if not np.all(np.isfinite(orientation)):
        row = int(np.argwhere(~np.isfinite(orientation).all(-1))[0][0]) if orientation.ndim > 1 else 0
        raise PositionFeatureError(f"{where}: position features {name!r} need the commanded roll and pitch, "
                                   f"which are not finite at step {row} (not recorded, e.g. on hardware)")
    return np.concatenate([hand_position, orientation], axis=-1)


def in_effect(pose_targets: np.ndarray) -> np.ndarray:
    """(T, 5) targets *sent* at each step -> (T, 5) the target in effect while each step's F_t is measured:
    row t is the target sent at t-1, row 0 the one sent at 0 (the start pose is not recorded)."""
    pose_targets = np.asarray(pose_targets)
    return np.concatenate([pose_targets[:1], pose_targets[:-1]], axis=0)


def sequence_position_features(features: str | NetworkConfig, hand_positions: np.ndarray,
                               pose_targets: np.ndarray | None, *, where: str) -> np.ndarray:
    """x_t of every row of a recording: hand positions (T, 3) [mm] and the pose targets sent at each step
    (T, 5) (or None where not recorded) -> (T, N_x) float32; ``where`` names the recording in errors."""
    if pose_targets is None or not uses_orientation(features):
        return position_features(features, hand_positions, None, where=where)
    return position_features(features, hand_positions, in_effect(pose_targets), where=where)


def trial_position_features(features: str | NetworkConfig, trial: Any) -> np.ndarray:
    """x_t of every row of a :class:`~ttnpb.data.trial.Trial` (T, N_x); a trial without recorded pose
    targets, with orientation features, raises naming the trial (and its file, where known)."""
    source = trial.attrs.get("file")  # the dataset file it was read from, where known
    where = f"{source}: {trial.name}" if source else f"trial {trial.name}"
    return sequence_position_features(features, trial.position, trial.pose_targets, where=where)


def baseline_mismatch(model: NetworkConfig, baseline: NetworkConfig) -> str | None:
    """Why a baseline network cannot be compared with the model on the same x_t (None: it can)."""
    if model.position_features == baseline.position_features:
        return None
    return (f"the no-PB baseline's position features ({baseline.position_features!r}) differ from the "
            f"model's ({model.position_features!r})")


def require_xyz(features: str | NetworkConfig, what: str) -> None:
    """Refuse a model whose x_t holds more than the hand position in a part that cannot build it yet."""
    name = _name(features)
    if name != "xyz":
        raise PositionFeatureError(f"{what} supports only models with position features 'xyz'; this model's "
                                   f"are {name!r}")


class RecordFeatures:
    """x_t of the loop's step records fed one at a time (a record holds the pose target sent *at* its step;
    x_t needs the one in effect, sent at the step before): :func:`in_effect`, online. Call
    :meth:`reset` at the start of each trial."""

    def __init__(self, features: str | NetworkConfig) -> None:
        self.features = _name(features)
        self._sent: np.ndarray | None = None  # (5,) the pose target sent at the previous step

    def reset(self) -> None:
        self._sent = None

    def __call__(self, hand_position: np.ndarray, pose_target: np.ndarray, *,
                 where: str = "x_t") -> np.ndarray:
        """(3,) [mm] hand position and (5,) pose target sent at this step -> (N_x,) x_t."""
        in_effect_now = pose_target if self._sent is None else self._sent
        self._sent = np.asarray(pose_target, dtype=np.float64).copy()
        return position_features(self.features, hand_position, in_effect_now, where=where)
