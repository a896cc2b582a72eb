"""Input policies for the wiping loop from a trained model: Basic, or the gradient MPC with a fixed PB or
the PB estimator running during control.

A run's PB is given as a controller name or a PB specification (:func:`resolve_pb`): ``basic``/``none``
(constant u), ``correct`` (the PB learned for the trained surface the run names as correct: by default
the one with the simulated surface's name, ``--pb-surface`` otherwise), ``wrong`` (the PB learned for
another surface), ``adaptive``/``online`` (estimated during the run from p = 0), a trained surface's name,
or a pair ``x,y``. The PB is chosen apart from the simulated material, so a new material can run with any
trained PB. :func:`make_policy` turns the resolved PB into the loop's input policy.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from scipy.spatial.distance import pdist

from ttnpb.config import WipeConfig, config_or_default
from ttnpb.control.loop import ConstantInput, InputPolicy
from ttnpb.errors import TTNPBError
from ttnpb.model.recognition import RecognitionConfig, make_estimator
from ttnpb.planning.mpc import MPCPolicy, PlannerConfig
from ttnpb.planning.tasks import Task

logger = logging.getLogger(__name__)
_warned_off_the_map: set[tuple[float, ...]] = set()  # (PB, trained PBs) already warned about in this process


class ControllerError(TTNPBError, ValueError):
    """An unknown controller or PB specification."""


def warn_if_off_the_map(model, pb: np.ndarray, what: str = "--pb") -> bool:
    """Log a warning, and return True, when ``pb`` (2,) lies farther from every trained PB than the trained
    PBs lie from each other: the model never saw a PB there, so its predictions, and a plan made with
    them, extrapolate. A PB far off the map is still a valid choice (e.g. to probe the model), so it is
    not refused. A model whose PBs all coincide (the no-PB network) has no map to leave. Each PB is
    warned about once per process and model (a run resolves its PB where it is checked and again where it
    starts)."""
    trained = model.pbs_numpy()  # (K, 2)
    diameter = float(pdist(trained).max()) if len(trained) > 1 else 0.0
    distances = np.linalg.norm(trained - pb, axis=1)  # (K,)
    nearest = int(np.argmin(distances))
    if diameter == 0.0 or distances[nearest] <= diameter:
        return False
    key = (*map(float, pb), *trained.ravel())
    if key in _warned_off_the_map:
        return True
    _warned_off_the_map.add(key)
    logger.warning("%s %s,%s lies %.3g from the nearest trained PB (%s's), farther than the trained PBs "
                   "lie from each other (at most %.3g): the model's predictions there are an extrapolation",
                   what, f"{pb[0]:g}", f"{pb[1]:g}", distances[nearest], model.trials[nearest].surface,
                   diameter)
    return True


def parse_pb_pair(spec: str, what: str = "--pb") -> np.ndarray:
    """A PB given as ``x,y`` -> (2,); a :class:`ControllerError` naming ``what`` unless it is two finite
    numbers."""
    try:
        values = np.array([float(v) for v in str(spec).split(",")])
    except ValueError:
        raise ControllerError(f"{what} {spec!r}: expected two numbers 'x,y'") from None
    if values.shape != (2,) or not np.all(np.isfinite(values)):
        raise ControllerError(f"{what} {spec!r}: expected two finite numbers 'x,y'")
    return values


def resolve_pb(model, spec: str, correct_surface: str | None,
               wrong_surface: str | None = None, what: str = "--pb") -> np.ndarray | str | None:
    """A controller or PB spec -> a fixed PB (2,), ``"online"`` (adaptive) or None (basic).

    ``basic``/``none``; ``correct`` (the PB of the trained surface ``correct_surface``), ``wrong`` (the PB
    of ``wrong_surface``); ``adaptive``/``online``; a trained surface's name; or ``x,y``. ``what`` names
    the spec in the message of a bad one (the flag, or ``controller``).
    """
    text = str(spec).strip().lower()
    if text in ("basic", "none"):
        return None
    if text in ("adaptive", "online"):
        return "online"
    if text == "correct":
        name = None if correct_surface is None else str(correct_surface)
        if name not in model.surfaces:
            raise ControllerError(f"controller 'correct' needs a trained PB for surface {name!r}, which the "
                                  f"model has not learned; choose one with --pb-surface "
                                  f"({', '.join(model.surfaces)})")
        return model.pb_for_surface(name)
    if text == "wrong":
        if wrong_surface is None:
            raise ControllerError("controller 'wrong' needs a wrong surface (e.g. --wrong-surface desk)")
        return model.pb_for_surface(wrong_surface)
    if "," in text:
        values = parse_pb_pair(spec, what)
        warn_if_off_the_map(model, values, what)
        return values
    if text in model.surfaces:
        return model.pb_for_surface(text)
    raise ControllerError(f"{what} {spec!r}: expected basic, correct, wrong, online (adaptive), x,y or a "
                          f"trained surface ({', '.join(model.surfaces)})")


def make_policy(model, task: Task, pb: np.ndarray | str | None, planner: PlannerConfig | None = None,
                recognition: RecognitionConfig | None = None,
                wipe_config: WipeConfig | None = None, estimator: str = "paper",
                encoder: Any = None) -> InputPolicy:
    """The input policy for a resolved PB (:func:`resolve_pb`). For ``"online"``, ``estimator`` names the
    online PB estimator (paper | encoder | hybrid, :func:`~ttnpb.model.recognition.make_estimator`;
    the last two need ``encoder``, a :class:`~ttnpb.model.encoder.FittedEncoder`)."""
    wipe_config = config_or_default("wipe_config", wipe_config, WipeConfig, ControllerError)
    if pb is None:
        return ConstantInput()
    if isinstance(pb, str):
        estimator = make_estimator(estimator, model.network, encoder, recognition)
        return MPCPolicy(model.network, task, estimator=estimator, planner=planner,
                         input_range=wipe_config.input_range)
    return MPCPolicy(model.network, task, pb=pb, planner=planner, input_range=wipe_config.input_range)
