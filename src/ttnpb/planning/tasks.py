"""Task definitions for contact control: a loss on predicted forces (what the planner minimises) and an
evaluation value on measured forces (what the experiments report).

A task's loss is a plain callable ``loss(forces, u) -> (B,)`` with

- ``forces``: (B, H, 24, 3) predicted F_{t+1}..F_{t+H} [sensor unit], taxel-major as the sensor gives it
  (``forces[..., 2]`` is F_z of the 24 taxels, :data:`~ttnpb.sensor.layout.RIGHT_MASK` selects the right
  line);
- ``u``: (B, H, 3) the planned input sequence **scaled to [-1, 1]** by its data-collection range
  (:class:`~ttnpb.config.InputRange`), the space the planner works in.

The paper's three losses and the smoothing term are here; a user task is any :class:`Task` (or a bare loss
function) importable by a dotted path, see :func:`load_task` and ``docs/tasks.md``. Each loss is averaged
over the horizon and divided by a force scale (:data:`FORCE_SCALE`, :data:`SHEAR_SCALE`): the minimiser is
the paper's, but with the paper's step sizes the scale sets how far u moves in one control step. The
scales and the smoothing weight are choices; their measurements are in ``docs/method.md`` (Tasks).
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import numbers
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ttnpb.errors import TTNPBError
from ttnpb.sensor.layout import LEFT_MASK, N_AXES, N_TAXELS, RIGHT_MASK

F_REF_Z = 200.0  # [sensor unit] target normal force on each taxel (tasks 1 and 3)
FORCE_SCALE = 20.0  # [sensor unit] divides forces in the losses of tasks 1 and 3 (see the docstring)
SHEAR_SCALE = 10.0  # [sensor unit] the same for task 2: F_y varies among taxels by a few units only
SMOOTHING_WEIGHT = 1.0  # weight of the smoothing term on the scaled u sequence (see the docstring)

# indices of u = (τ_ref_roll, τ_ref_pitch, f_ref_z), for Task.key_input
TAU_REF_ROLL, TAU_REF_PITCH, F_REF = 0, 1, 2
INPUT_NAMES = ("tau_ref_roll", "tau_ref_pitch", "f_ref_z")

_RIGHT_MASK_T = torch.tensor(RIGHT_MASK.copy())  # (24,) bool

LossFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (B, H, 24, 3), (B, H, 3) -> (B,)
EvalFn = Callable[[np.ndarray], float]  # (24, 3) measured F -> E


class TaskError(TTNPBError, ValueError):
    """A task could not be found or loaded, or its loss returned the wrong shape."""


# --------------------------------------------------------------------------------------------------
# The smoothing term
# --------------------------------------------------------------------------------------------------


def smoothing(u: torch.Tensor) -> torch.Tensor:
    """mean_k ||u_{k+1} − u_k||² over the horizon. u: (B, H, 3) scaled -> (B,); 0 for H = 1."""
    if u.shape[1] < 2:
        return u.new_zeros(u.shape[0])
    return (u[:, 1:] - u[:, :-1]).pow(2).sum(-1).mean(-1)


# --------------------------------------------------------------------------------------------------
# The paper's three losses (on predicted forces) and E1-E3 (on one measured frame)
# --------------------------------------------------------------------------------------------------


def normal_force_loss(forces: torch.Tensor, u: torch.Tensor, f_ref: float = F_REF_Z,
                      force_scale: float = FORCE_SCALE) -> torch.Tensor:
    """Task 1: ||F_z,pred − F_ref_z||², F_ref_z on every taxel. (B, H, 24, 3) -> (B,)."""
    err = (forces[..., 2] - f_ref) / force_scale  # (B, H, 24)
    return err.pow(2).mean(-1).mean(-1)


def shear_variance_loss(forces: torch.Tensor, u: torch.Tensor,
                        force_scale: float = SHEAR_SCALE) -> torch.Tensor:
    """Task 2: Variance(F_y,pred) among the 24 taxels at each time, averaged over the horizon. -> (B,)."""
    fy = forces[..., 1] / force_scale  # (B, H, 24)
    return fy.var(dim=-1, unbiased=False).mean(-1)


def right_line_loss(forces: torch.Tensor, u: torch.Tensor, f_ref: float = F_REF_Z,
                    force_scale: float = FORCE_SCALE) -> torch.Tensor:
    """Task 3: ||F_right-z,pred − F_ref||² + ||F_left-z,pred||² (force onto the right line). -> (B,)."""
    fz = forces[..., 2] / force_scale  # (B, H, 24)
    right = _RIGHT_MASK_T.to(forces.device)
    err = torch.where(right, fz - f_ref / force_scale, fz)  # (B, H, 24)
    return err.pow(2).mean(-1).mean(-1)


def relative_shear_loss(forces: torch.Tensor, u: torch.Tensor, f_ref: float = F_REF_Z,
                        force_scale: float = SHEAR_SCALE, eps: float = 1.0) -> torch.Tensor:
    """Task 2 measured as the paper evaluates it (beyond the paper): the squared coefficient of variation
    of F_y,pred among the taxels, Var(F_y) / mean(|F_y|)², averaged over the horizon. -> (B,).

    The paper's task-2 loss, Variance(F_y), is lowered by pressing less (F_y scales with the normal
    force); E2 divides the spread by mean |F_y| so that it is not. This loss is E2² on the predicted
    forces, so the planner is asked for what E2 measures. It is scaled by (f_ref / force_scale)², i.e.
    it equals the paper's loss at a mean |F_y| of ``f_ref`` (``eps`` [sensor unit] guards against no
    contact)."""
    fy = forces[..., 1]  # (B, H, 24)
    spread = fy.var(dim=-1, unbiased=False) / fy.abs().mean(dim=-1).clamp_min(eps).pow(2)  # (B, H)
    return spread.mean(-1) * (f_ref / force_scale) ** 2


def e1_normal_force(forces: np.ndarray, f_ref: float = F_REF_Z) -> float:
    """E1 = ||F_z − F_ref_z||_2 over the 24 taxels. forces: (24, 3) [sensor unit]."""
    return float(np.linalg.norm(forces[:, 2] - f_ref))


def e2_shear_spread(forces: np.ndarray, eps: float = 1e-6) -> float:
    """E2 = Std(F_y) / mean(|F_y|) over the 24 taxels (dimensionless)."""
    fy = forces[:, 1]
    return float(np.std(fy) / max(float(np.mean(np.abs(fy))), eps))


def e3_right_line(forces: np.ndarray, f_ref: float = F_REF_Z) -> float:
    """E3 = ||F_right-z − F_ref||_2 + ||F_left-z||_2."""
    fz = forces[:, 2]
    return float(np.linalg.norm(fz[RIGHT_MASK] - f_ref) + np.linalg.norm(fz[LEFT_MASK]))


# --------------------------------------------------------------------------------------------------
# Task
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Task:
    """What the contact should be: the planner minimises :meth:`objective`; runs report :meth:`evaluate`.

    ``loss`` (B, H, 24, 3), (B, H, 3) -> (B,) as in the module docstring; ``evaluate`` (24, 3) -> float,
    smaller is better (None: the loss itself on the one measured frame, without the smoothing term);
    ``key_input`` the index of u that the experiments plot over time (0 τ_ref_roll, 1 τ_ref_pitch,
    2 f_ref_z).
    """

    name: str
    loss: LossFn
    evaluate_fn: EvalFn | None = None
    key_input: int = F_REF
    smoothing_weight: float = SMOOTHING_WEIGHT
    description: str = ""
    metadata: dict[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not callable(self.loss):
            raise TaskError(f"task {self.name!r}: loss must be callable, got {type(self.loss).__name__}")
        if self.key_input not in (0, 1, 2):
            raise TaskError(f"task {self.name!r}: key_input = {self.key_input!r}, expected 0, 1 or 2")
        if not self.smoothing_weight >= 0:
            raise TaskError(f"task {self.name!r}: smoothing_weight = {self.smoothing_weight!r}, "
                            "expected >= 0")

    def objective(self, forces: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """loss + smoothing_weight · smoothing(u). (B, H, 24, 3), (B, H, 3) -> (B,)."""
        value = self._call_loss(forces, u)
        if value.shape != (forces.shape[0],):
            raise TaskError(f"task {self.name!r}: loss returned shape {tuple(value.shape)}, expected "
                            f"({forces.shape[0]},) (one value per batch element)")
        if not bool(torch.isfinite(value.detach()).all()):
            bad = value.detach()[~torch.isfinite(value.detach())][0].item()
            raise TaskError(f"task {self.name!r}: its loss on the predicted forces is {bad}, expected finite "
                            "values")
        if self.smoothing_weight:
            value = value + self.smoothing_weight * smoothing(u)
        return value

    def _call_loss(self, forces: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The user's loss; an exception it raises becomes a TaskError naming the task and the user's line."""
        try:
            return self.loss(forces, u)
        except (KeyboardInterrupt, TaskError):
            raise
        except BaseException as err:  # noqa: BLE001 - the user's loss failed during a run: one line
            raise TaskError(f"task {self.name!r}: its loss failed{_user_frame(err)}: "
                            f"{type(err).__name__}: {err}") from None

    def evaluate(self, forces: np.ndarray) -> float:
        """The evaluation value E of one measured frame (24, 3) [sensor unit]; an exception of the user's
        evaluation or loss becomes a TaskError naming the task and the user's line."""
        try:
            return self._evaluate(forces)
        except (KeyboardInterrupt, TaskError):
            raise
        except BaseException as err:  # noqa: BLE001 - the user's evaluation failed during a run
            raise TaskError(f"task {self.name!r}: its evaluation failed{_user_frame(err)}: "
                            f"{type(err).__name__}: {err}") from None

    def _evaluate(self, forces: np.ndarray) -> float:
        if self.evaluate_fn is not None:
            forces = np.asarray(forces, dtype=np.float64).reshape(N_TAXELS, N_AXES)
            return float(self.evaluate_fn(forces))
        return self._frame_loss(forces, self.loss)

    def frame_loss(self, forces: np.ndarray) -> float:
        """The task's loss (without the smoothing term) on one measured frame (24, 3) [sensor unit]: what
        the planner minimises, measured on the forces it got rather than predicted. Where the paper's
        evaluation E is not the loss (task 2: E2 divides the spread by mean |F_y|, the loss does not),
        the two can disagree."""
        return self._frame_loss(forces, self._call_loss)

    @staticmethod
    def _frame_loss(forces: np.ndarray, loss: LossFn) -> float:
        forces = np.asarray(forces, dtype=np.float64).reshape(N_TAXELS, N_AXES)
        with torch.no_grad():
            f = torch.as_tensor(forces, dtype=torch.float32)[None, None]  # (1, 1, 24, 3)
            return float(loss(f, torch.zeros(1, 1, 3))[0])

    @property
    def key_input_name(self) -> str:
        return INPUT_NAMES[self.key_input]

    def with_smoothing(self, weight: float) -> Task:
        return replace(self, smoothing_weight=weight)


TASK1 = Task("task1", normal_force_loss, e1_normal_force, key_input=F_REF,
             description="the same normal force F_ref_z = 200 on every taxel")
TASK2 = Task("task2", shear_variance_loss, e2_shear_spread, key_input=TAU_REF_ROLL,
             description="even shear force F_y over the taxels")
TASK3 = Task("task3", right_line_loss, e3_right_line, key_input=TAU_REF_ROLL,
             description="press with the right line of taxels only (F_ref = 200 there, 0 elsewhere)")
PAPER_TASKS: dict[int, Task] = {1: TASK1, 2: TASK2, 3: TASK3}
# Beyond the paper: task 2 with a loss that is its evaluation E2 (see relative_shear_loss); on the command
# line ``--task ttnpb.planning.tasks:TASK2_RELATIVE``.
TASK2_RELATIVE = Task("task2_relative", relative_shear_loss, e2_shear_spread, key_input=F_REF,
                      description="even shear force F_y relative to its mean (E2 itself as the loss)")


def load_task(spec: int | str | Task | LossFn) -> Task:
    """A task from ``1``/``2``/``3`` (or ``"task1"``...), a dotted import path, a :class:`Task` or a bare
    loss function.

    The path is ``package.module:name`` or ``package.module.name``; ``name`` may be a :class:`Task`, a
    function returning a Task (called with no arguments), or a bare loss function
    ``loss(forces (B, H, 24, 3), u (B, H, 3)) -> (B,)`` (wrapped into a Task named after it, evaluated
    by its own loss on the measured frame, smoothing added as for the paper's tasks). A Task or a loss
    given from Python passes the same trial call (:func:`check_task`) as one loaded by its path.
    """
    if isinstance(spec, Task):
        return check_task(spec)
    if callable(spec) and not isinstance(spec, type):
        name = getattr(spec, "__name__", "custom")
        return check_task(Task(name=name, loss=spec,
                               description=(getattr(spec, "__doc__", None) or "").strip().split("\n")[0]))
    if isinstance(spec, bool) or not isinstance(spec, numbers.Integral | str):
        raise TaskError(f"task {spec!r}: expected 1, 2, 3, a dotted path like 'mypkg.tasks:even_force', "
                        "a Task or a loss function")
    text = str(spec).strip()
    key = text[4:] if text.lower().startswith("task") else text
    if key.isdigit():
        number = int(key)
        if number not in PAPER_TASKS:
            raise TaskError(f"task {spec!r}: the paper's tasks are 1, 2 and 3 (or give a dotted path "
                            "package.module:name to your own)")
        return PAPER_TASKS[number]
    if ":" in text:
        module_name, _, attr = text.partition(":")
    else:
        module_name, _, attr = text.rpartition(".")
    if not module_name or not attr:
        raise TaskError(f"task {spec!r}: expected 1, 2, 3 or a dotted path like 'mypkg.tasks:even_force'")
    module = _import_task_module(spec, module_name)
    try:
        obj = getattr(module, attr)
    except AttributeError:
        raise TaskError(f"task {spec!r}: module {module_name!r} has no attribute {attr!r}") from None
    return check_task(_task_from_object(spec, attr, obj), spec)


def _import_task_module(spec: object, module_name: str) -> Any:
    """Import the user's task module; any failure (not found, a syntax error, an exception raised at
    import) becomes a TaskError naming the module and the user's own file and line."""
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if err.name is not None and module_name.startswith(err.name):
            raise TaskError(f"task {spec!r}: cannot import module {module_name!r} ({err})") from None
        where = _user_frame(err)
        raise TaskError(f"task {spec!r}: importing module {module_name!r} failed{where}: {err}") from None
    except SyntaxError as err:
        where = f" at {err.filename}:{err.lineno}" if err.filename else ""
        raise TaskError(f"task {spec!r}: module {module_name!r} has a syntax error{where}: "
                        f"{err.msg}") from None
    except KeyboardInterrupt:
        raise
    except BaseException as err:  # noqa: BLE001 - the user's code raised at import: report it, no traceback
        raise TaskError(f"task {spec!r}: importing module {module_name!r} failed{_user_frame(err)}: "
                        f"{type(err).__name__}: {err}") from None


_IMPORTLIB_DIR = str(Path(importlib.__file__).parent)


def _user_frame(err: BaseException) -> str:
    """' at FILE:LINE (CODE)' of the innermost frame outside Python's import machinery, this module and
    the code dataclasses generate (a badly built Task is reported at the user's line), or ''."""
    frames = [f for f in traceback.extract_tb(err.__traceback__) if not f.filename.startswith("<")
              and f.filename not in (__file__, dataclasses.__file__)
              and not f.filename.startswith(_IMPORTLIB_DIR)]
    if not frames:
        return ""
    frame = frames[-1]
    code = f" ({frame.line.strip()})" if frame.line else ""
    return f" at {frame.filename}:{frame.lineno}{code}"


def _task_from_object(spec: object, attr: str, obj: Any) -> Task:
    if isinstance(obj, Task):
        return obj
    if isinstance(obj, type) or not callable(obj):
        raise TaskError(f"task {spec!r}: {attr!r} is not a Task or a loss function")
    # a factory returning a Task takes no arguments; a loss takes (forces, u)
    try:
        n_required = sum(1 for p in inspect.signature(obj).parameters.values()
                         if p.default is p.empty and p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD))
    except (TypeError, ValueError):
        n_required = 2
    if n_required == 0:
        try:
            task = obj()
        except KeyboardInterrupt:
            raise
        except BaseException as err:  # noqa: BLE001 - the user's factory failed: say so in one line
            raise TaskError(f"task {spec!r}: {attr}() failed{_user_frame(err)}: "
                            f"{type(err).__name__}: {err}") from None
        if not isinstance(task, Task):
            raise TaskError(f"task {spec!r}: {attr}() returned {type(task).__name__}, expected a Task")
        return task
    return Task(name=attr, loss=obj, description=(obj.__doc__ or "").strip().split("\n")[0])


def check_task(task: Task, spec: object = None) -> Task:
    """One trial call of the task on zero forces and inputs, before any run starts: its objective must
    give one finite value per batch element and its evaluation a finite number. Returns ``task``."""
    label = task.name if spec is None else spec
    forces, u = torch.zeros(2, 3, N_TAXELS, N_AXES), torch.zeros(2, 3, 3)  # (B, H, 24, 3), (B, H, 3)
    try:
        value = task.loss(forces, u)
    except KeyboardInterrupt:
        raise
    except BaseException as err:  # noqa: BLE001 - the user's loss failed on a well-formed call
        raise TaskError(f"task {label!r}: a trial call loss(forces (2, 3, 24, 3), u (2, 3, 3)) failed"
                        f"{_user_frame(err)}: {type(err).__name__}: {err}") from None
    if not isinstance(value, torch.Tensor):
        raise TaskError(f"task {label!r}: its loss returned {type(value).__name__}, expected a tensor of "
                        "shape (B,)")
    if value.shape == (forces.shape[0],) and not bool(torch.isfinite(value).all()):
        raise TaskError(f"task {label!r}: its loss on zero forces and inputs is {value.tolist()}, expected "
                        "finite values")
    task.objective(forces, u)  # checks the shape (B,)
    try:
        evaluation = task._evaluate(np.zeros((N_TAXELS, N_AXES)))
    except KeyboardInterrupt:
        raise
    except BaseException as err:  # noqa: BLE001
        raise TaskError(f"task {label!r}: a trial evaluation on a zero frame (24, 3) failed"
                        f"{_user_frame(err)}: {type(err).__name__}: {err}") from None
    if not np.isfinite(evaluation):
        raise TaskError(f"task {label!r}: its evaluation of a zero frame is {evaluation}, expected a finite "
                        "number")
    return task
