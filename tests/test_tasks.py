"""The paper's task losses and evaluation values, the smoothing term, and loading tasks by name or path."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ttnpb.planning.tasks import (
    F_REF_Z,
    PAPER_TASKS,
    TASK1,
    TASK2,
    TASK3,
    Task,
    TaskError,
    e1_normal_force,
    e2_shear_spread,
    e3_right_line,
    load_task,
    normal_force_loss,
    smoothing,
)
from ttnpb.sensor.layout import LEFT_MASK, RIGHT_MASK


def even_normal_force(forces: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Even normal force: the variance of F_z over the taxels (a user task, loaded by dotted path)."""
    return (forces[..., 2] / 100.0).var(dim=-1, unbiased=False).mean(-1)


def float_loss(forces: torch.Tensor, u: torch.Tensor) -> float:
    """A loss that returns a Python float, not a tensor of one value per sequence."""
    return float(forces.sum())


def not_a_task() -> int:
    return 3


def failing_factory() -> Task:
    settings: dict[str, float] = {}
    return Task("never", normal_force_loss, smoothing_weight=settings["smoothing"])


def _nan_evaluation(forces: np.ndarray) -> float:
    return float("nan")


def _raising_evaluation(forces: np.ndarray) -> float:
    raise KeyError("no such taxel")


def _summed(forces: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    return forces.sum(dim=(1, 2, 3))


NAN_EVALUATION = Task("nan_evaluation", _summed, _nan_evaluation)
RAISING_EVALUATION = Task("raising_evaluation", _summed, _raising_evaluation)


def _frames(fz: np.ndarray, fy: np.ndarray | None = None) -> np.ndarray:
    forces = np.zeros((24, 3))
    forces[:, 2] = fz
    if fy is not None:
        forces[:, 1] = fy
    return forces


def _batch(frame: np.ndarray, horizon: int = 4) -> torch.Tensor:
    return torch.as_tensor(frame, dtype=torch.float64)[None, None].expand(1, horizon, 24, 3)


def test_each_task_is_zero_exactly_at_its_target_contact() -> None:
    u = torch.zeros(1, 4, 3, dtype=torch.float64)
    even = _frames(np.full(24, F_REF_Z))
    right = _frames(np.where(RIGHT_MASK, F_REF_Z, 0.0))
    uniform_shear = _frames(np.full(24, 150.0), np.full(24, 30.0))
    assert float(TASK1.loss(_batch(even), u)[0]) == pytest.approx(0.0, abs=1e-12)
    assert TASK1.evaluate(even) == pytest.approx(0.0, abs=1e-9)
    assert float(TASK3.loss(_batch(right), u)[0]) == pytest.approx(0.0, abs=1e-12)
    assert TASK3.evaluate(right) == pytest.approx(0.0, abs=1e-9)
    assert float(TASK2.loss(_batch(uniform_shear), u)[0]) == pytest.approx(0.0, abs=1e-12)
    assert TASK2.evaluate(uniform_shear) == pytest.approx(0.0, abs=1e-9)
    # and each is positive away from it
    assert float(TASK1.loss(_batch(right), u)[0]) > 0.1
    assert float(TASK3.loss(_batch(even), u)[0]) > 0.1


def test_evaluation_values_follow_the_paper_formulas() -> None:
    rng = np.random.default_rng(0)
    forces = rng.normal(100.0, 40.0, size=(24, 3))
    fz, fy = forces[:, 2], forces[:, 1]
    assert e1_normal_force(forces) == pytest.approx(np.sqrt(np.sum((fz - 200.0) ** 2)))
    assert e2_shear_spread(forces) == pytest.approx(np.std(fy) / np.mean(np.abs(fy)))
    expected3 = np.sqrt(np.sum((fz[RIGHT_MASK] - 200.0) ** 2)) + np.sqrt(np.sum(fz[LEFT_MASK] ** 2))
    assert e3_right_line(forces) == pytest.approx(expected3)


def test_losses_are_scaled_squared_norms_averaged_over_the_horizon() -> None:
    rng = np.random.default_rng(1)
    forces = torch.as_tensor(rng.normal(100.0, 50.0, size=(3, 4, 24, 3)))  # (B, H, 24, 3)
    u = torch.zeros(3, 4, 3, dtype=torch.float64)
    fz = forces[..., 2].numpy()
    expected = (((fz - 200.0) / 20.0) ** 2).mean(axis=(1, 2))  # (B,)
    np.testing.assert_allclose(TASK1.loss(forces, u).numpy(), expected, rtol=1e-12)
    fy = forces[..., 1].numpy()
    np.testing.assert_allclose(TASK2.loss(forces, u).numpy(), (fy / 10.0).var(axis=-1).mean(-1), rtol=1e-12)
    target = np.where(RIGHT_MASK, 200.0, 0.0)
    np.testing.assert_allclose(TASK3.loss(forces, u).numpy(),
                               (((fz - target) / 20.0) ** 2).mean(axis=(1, 2)), rtol=1e-12)


def test_smoothing_penalises_changes_of_u_only() -> None:
    constant = torch.full((2, 4, 3), 0.3)
    assert torch.all(smoothing(constant) == 0)
    ramp = torch.arange(4.0)[None, :, None].expand(1, 4, 3) * 0.1  # steps of 0.1 in each of 3 components
    assert float(smoothing(ramp)[0]) == pytest.approx(3 * 0.01)
    forces = torch.full((1, 4, 24, 3), 200.0)
    assert float(TASK1.objective(forces, ramp)[0]) == pytest.approx(TASK1.smoothing_weight * 0.03)


@pytest.mark.parametrize("spec, expected", [(1, TASK1), ("2", TASK2), ("task3", TASK3), (TASK2, TASK2)])
def test_paper_tasks_load_by_number_or_name(spec: object, expected: Task) -> None:
    assert load_task(spec) is expected
    assert PAPER_TASKS[int(expected.name[-1])] is expected


def test_a_user_loss_function_loads_by_dotted_path_and_evaluates_itself() -> None:
    task = load_task(f"{__name__}:even_normal_force")
    assert task.name == "even_normal_force"
    assert task.description.startswith("Even normal force")
    even = _frames(np.full(24, 120.0))
    uneven = _frames(np.where(RIGHT_MASK, 300.0, 0.0))
    assert task.evaluate(even) == pytest.approx(0.0, abs=1e-9)
    assert task.evaluate(uneven) > 1.0
    assert load_task(f"{__name__}.even_normal_force").name == "even_normal_force"  # dotted form too
    assert load_task("ttnpb.planning.tasks:TASK1") is TASK1


@pytest.mark.parametrize("spec, message", [
    (4, "the paper's tasks are 1, 2 and 3"),
    ("no_such_module_xyz:loss", "cannot import module"),
    ("ttnpb.planning.tasks:missing", "has no attribute 'missing'"),
    ("ttnpb.planning.tasks:F_REF_Z", "is not a Task or a loss function"),
    ("justaname", "expected 1, 2, 3 or a dotted path"),
])
def test_bad_task_specs_say_what_is_wrong(spec: object, message: str) -> None:
    with pytest.raises(TaskError, match=message):
        load_task(spec)


def test_a_loss_of_the_wrong_shape_is_reported() -> None:
    task = Task("summed", lambda forces, u: forces.sum())
    with pytest.raises(TaskError, match=r"returned shape \(\), expected \(2,\)"):
        task.objective(torch.zeros(2, 4, 24, 3), torch.zeros(2, 4, 3))


def test_frame_loss_is_the_planned_loss_on_a_measured_frame_and_differs_from_e2():
    from ttnpb.planning.tasks import TASK2

    rng = np.random.default_rng(0)
    frame = rng.normal(0.0, 5.0, size=(24, 3))
    frame[:, 1] += 100.0
    assert TASK2.frame_loss(frame) == pytest.approx(np.var(frame[:, 1] / 10.0), rel=1e-5)
    # pressing half as hard halves F_y: the loss falls four-fold, E2 (spread over mean |F_y|) not at all
    assert TASK2.frame_loss(frame / 2) == pytest.approx(TASK2.frame_loss(frame) / 4, rel=1e-5)
    assert TASK2.evaluate(frame / 2) == pytest.approx(TASK2.evaluate(frame), rel=1e-9)


def test_the_relative_shear_loss_is_e2_squared_and_does_not_reward_pressing_less():
    from ttnpb.planning.tasks import TASK2_RELATIVE, load_task

    rng = np.random.default_rng(1)
    frame = rng.normal(0.0, 5.0, size=(24, 3))
    frame[:, 1] += 100.0
    assert load_task("ttnpb.planning.tasks:TASK2_RELATIVE") is TASK2_RELATIVE
    e2 = TASK2_RELATIVE.evaluate(frame)
    assert TASK2_RELATIVE.frame_loss(frame) == pytest.approx(e2 ** 2 * 20.0 ** 2, rel=1e-5)
    assert TASK2_RELATIVE.frame_loss(frame / 2) == pytest.approx(TASK2_RELATIVE.frame_loss(frame), rel=1e-5)
    # differentiable in the forces, one value per candidate
    forces = torch.tensor(np.stack([frame, frame / 2])[:, None], dtype=torch.float32, requires_grad=True)
    loss = TASK2_RELATIVE.objective(forces, torch.zeros(2, 1, 3))
    loss.sum().backward()
    assert loss.shape == (2,) and torch.isfinite(forces.grad).all()


@pytest.mark.parametrize("attr, message", [
    ("float_loss", r"its loss returned float, expected a tensor of shape \(B,\)"),
    ("not_a_task", r"not_a_task\(\) returned int, expected a Task"),
    ("failing_factory", r"failing_factory\(\) failed at .*test_tasks.py:\d+ .*: KeyError: 'smoothing'"),
    ("NAN_EVALUATION", r"its evaluation of a zero frame is nan, expected a finite number"),
    ("RAISING_EVALUATION", r"a trial evaluation on a zero frame \(24, 3\) failed at .*test_tasks.py:\d+ .*"
                           r"KeyError: 'no such taxel'"),
])
def test_a_task_that_fails_its_trial_call_is_refused_at_loading(attr: str, message: str) -> None:
    with pytest.raises(TaskError, match=f"^task '{__name__}:{attr}': .*{message}"):
        load_task(f"{__name__}:{attr}")


def test_task_settings_are_checked() -> None:
    with pytest.raises(TaskError, match="task 'bad': loss must be callable, got int"):
        Task("bad", 3)  # type: ignore[arg-type]
    with pytest.raises(TaskError, match="task 'bad': key_input = 3, expected 0, 1 or 2"):
        Task("bad", normal_force_loss, key_input=3)
    with pytest.raises(TaskError, match="task 'bad': smoothing_weight = -0.5, expected >= 0"):
        Task("bad", normal_force_loss, smoothing_weight=-0.5)
    ramp = torch.arange(12.0, dtype=torch.float64).reshape(1, 4, 3)  # u changes, the forces are on target
    assert TASK1.with_smoothing(0.0).objective(_batch(_frames(np.full(24, F_REF_Z))), ramp) == 0.0
    assert TASK1.objective(_batch(_frames(np.full(24, F_REF_Z))), ramp) == pytest.approx(27.0)


def test_a_task_or_a_loss_given_from_python_passes_the_same_trial_call() -> None:
    def summed_force(forces: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Total normal force."""
        return forces[..., 2].sum(dim=(1, 2))

    task = load_task(summed_force)  # docs/tasks.md: "pass the Task (or the function) directly"
    assert task.name == "summed_force" and task.description == "Total normal force."
    assert load_task(task) is task
    for bad, message in [(Task("t", lambda f, u: 1 / 0), r"a trial call loss\(.*ZeroDivisionError"),
                         (Task("t", lambda f, u: 1.0), r"its loss returned float, expected a tensor"),
                         (Task("t", lambda f, u: np.zeros(f.shape[0])), r"its loss returned ndarray"),
                         (Task("t", lambda f, u: f.sum()), r"loss returned shape \(\), expected \(2,\)"),
                         (lambda f, u: f.sum((1, 2, 3)) * float("nan"),
                          r"its loss on zero forces and inputs is \[nan, nan\], expected finite values"),
                         (Task("t", summed_force, evaluate_fn=lambda f: "x"),
                          r"a trial evaluation .*ValueError")]:
        with pytest.raises(TaskError, match=message):
            load_task(bad)
    with pytest.raises(TaskError, match=r"task 2.5: expected 1, 2, 3, a dotted path .*, a Task or a loss"):
        load_task(2.5)  # type: ignore[arg-type]
    assert load_task(np.int64(2)) is PAPER_TASKS[2]
