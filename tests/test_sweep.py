"""The sweep YAML: what it accepts and the one-line errors for what it does not (no Ray needed; the sweep
itself runs in tests/test_ray.py)."""

import re
from pathlib import Path

import pytest
import yaml

from ttnpb.cli import main
from ttnpb.experiments.sweep import Dimension, SweepConfigError, load_sweep_config

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "sweep.yaml"


def write(tmp_path, data) -> Path:
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    return path


GOOD = {"dataset": "train.h5", "objective": "ttnpb_4step", "search": {"train.pb_lr": {"grid": [0.001, 0.01]}}}


def test_the_example_loads_with_paths_relative_to_its_file():
    config = load_sweep_config(EXAMPLE)
    assert config.objective == "e_ave" and config.mode == "min" and config.control.task == 2
    assert config.search["train.pb_lr"] == Dimension("grid", (0.001, 0.003, 0.01))
    assert config.search["task.smoothing_weight"].kind == "choice"
    assert config.dataset == str((EXAMPLE.parent / "../runs/demo/replica0/data/train.h5").resolve())
    assert config.trains


def test_a_planner_only_sweep_uses_the_given_model(tmp_path):
    config = load_sweep_config(write(tmp_path, {**GOOD, "model": "m.pt", "objective": "e_ave",
                                                "search": {"planner.gamma_max": {"loguniform": [0.01, 0.3]}},
                                                "control": {"surface": "foam", "task": 1}}))
    assert not config.trains and config.model == str(tmp_path / "m.pt")


@pytest.mark.parametrize(("change", "message"), [
    ({"colour": 1}, r"unknown field\(s\) colour"),
    ({"search": {"train.speed": {"grid": [1]}}}, r"search.train.speed: expected train.<TrainConfig field>"),
    ({"search": {"train.pb_lr": {"grid": []}}}, r"search.train.pb_lr.grid: expected a non-empty list"),
    ({"search": {"train.pb_lr": {"loguniform": [0, 1]}}}, r"loguniform: expected \[low, high\] with low <"),
    ({"search": {"train.pb_lr": [0.1]}}, r"expected one of \{grid, choice, uniform, loguniform"),
    ({"objective": "accuracy"}, r"objective = 'accuracy'; valid: nn_same_surface"),
    ({"mode": "best"}, r"mode = 'best'; expected min or max"),
    ({"samples": 0}, r"samples = 0: expected a positive integer"),
    ({"train": {"epochs": "many"}}, r"train.epochs"),
    ({"objective": "e_ave"}, r"needs a control run: add a 'control' section"),
    ({"search": None}, r"search: expected a mapping"),
])
def test_bad_sweep_configs_name_the_field(tmp_path, change, message):
    with pytest.raises(SweepConfigError, match=message):
        load_sweep_config(write(tmp_path, {**GOOD, **change}))


CONTROL = {"objective": "e_ave", "control": {"surface": "foam", "task": 2}}


@pytest.mark.parametrize(("change", "message"), [
    ({"dataset": 5}, r"dataset = 5: expected the path of the training data"),
    ({"dataset": None}, r"dataset = None: expected the path of the training data"),
    ({"model": ["a", "b"]}, r"model = \['a', 'b'\]: expected the path of a trained model, or null"),
    ({"search": {"train.pb_lr": {"uniform": [0.001, float("inf")]}}},
     r"search.train.pb_lr.uniform\[1\] = inf: expected a finite number"),
    ({"search": {"train.pb_lr": {"uniform": [0.0, 0.01]}}},
     r"search.train.pb_lr.uniform\[0\]: training.pb_lr = 0.0: expected a positive number"),
    ({"search": {"train.pb_lr": {"grid": ["abc", None]}}},
     r"search.train.pb_lr.grid\[0\] = 'abc': expected a number"),
    ({"search": {"train.epochs": {"grid": [-1, 0]}}},
     r"search.train.epochs.grid\[0\]: training.epochs = -1: expected a positive number"),
    ({"search": {"train.epochs": {"uniform": [1, 10]}}},
     r"search.train.epochs.uniform: draws real numbers, but train.epochs takes an integer; use grid or"),
    ({"search": {"train.window": {"choice": [64]}}, "train": {"segment": 32}},
     r"search.train.window.choice\[0\]: training.segment = 32: expected >= window \(64\)"),
    ({**CONTROL, "search": {"planner.gamma_max": {"grid": ["x"]}}},
     r"search.planner.gamma_max.grid\[0\] = 'x': expected a number"),
    ({**CONTROL, "search": {"planner.horizon": {"grid": [4, 0]}}},
     r"search.planner.horizon.grid\[1\]: planner.horizon = 0: expected an integer >= 1"),
    ({**CONTROL, "search": {"task.smoothing_weight": {"choice": [0.1, -1.0]}}},
     r"search.task.smoothing_weight.choice\[1\]: task 'task2': smoothing_weight = -1.0, expected >= 0"),
    ({**CONTROL, "control": {"steps": -5}}, r"control: steps = -5: expected a positive integer"),
    ({**CONTROL, "control": {"seed": "x"}}, r"control.seed = 'x': expected an integer"),
    ({**CONTROL, "control": {"task": 99}}, r"control: task 99: the paper's tasks are 1, 2 and 3"),
    ({**CONTROL, "control": {"controller": "1,nan"}},
     r"control: controller '1,nan': expected two finite numbers 'x,y'$"),
    ({**CONTROL, "control": {"controller": "wrong"}},
     r"control: controller = 'wrong': a sweep names no wrong surface"),
    ({**CONTROL, "control": {"surface": "lava"}}, r"control: unknown surface 'lava'; valid names are"),
])
def test_bad_values_are_refused_when_the_file_is_read_not_in_a_trial(tmp_path, change, message):
    with pytest.raises(SweepConfigError, match=f"^{re.escape(str(tmp_path / 'sweep.yaml'))}: {message}"):
        load_sweep_config(write(tmp_path, {**GOOD, **change}))


def test_searched_values_that_fit_their_field_are_accepted(tmp_path):
    search = {"train.pb_lr": {"grid": [None, 0.01]}, "train.epochs": {"choice": [1, 10]},
              "planner.gamma_max": {"uniform": [0.01, 0.3]}, "task.smoothing_weight": {"grid": [0.0, 1.0]}}
    config = load_sweep_config(write(tmp_path, {**GOOD, **CONTROL, "search": search}))
    assert config.search["train.pb_lr"] == Dimension("grid", (None, 0.01))
    assert config.control.controller == "correct" and config.control.steps == 60
    # a fixed PB and a trained surface's name (checked against each trial's model) are controllers too
    for controller in ("0.5,-0.2", "desk", "adaptive"):
        control = {"control": {**CONTROL["control"], "controller": controller}}
        assert load_sweep_config(write(tmp_path, {**GOOD, **CONTROL, **control})).control.controller == \
            controller


def test_train_settings_are_checked_in_every_combination_they_are_swept_in(tmp_path):
    # the window may pass the base segment where the segment is swept up with it ...
    both = {"train.window": {"grid": [16, 48]}, "train.segment": {"grid": [48, 64]}}
    config = load_sweep_config(write(tmp_path, {**GOOD, "search": both, "train": {"segment": 32}}))
    assert config.search["train.window"].values == (16, 48)
    # ... and a combination that one trial would run is refused when the file is read
    clash = {"train.window": {"grid": [16, 48]}, "train.segment": {"choice": [32, 64]}}
    with pytest.raises(SweepConfigError, match=r"sweep.yaml: search.train.segment.choice\[0\] with "
                                               r"search.train.window.grid\[1\]: training.segment = 32: "
                                               r"expected >= window \(48\)$"):
        load_sweep_config(write(tmp_path, {**GOOD, "search": clash}))


def test_the_command_prints_one_line_for_a_bad_file(tmp_path, capsys):
    assert main(["sweep", str(write(tmp_path, "dataset: [unclosed")), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ttnpb: error: ") and "not valid YAML" in err[0]
    assert main(["sweep", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "out")]) == 2
    assert "cannot read the sweep config" in capsys.readouterr().err
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(b"\xc4\x00 not text")
    assert main(["sweep", str(binary), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"ttnpb: error: {binary}: not a YAML text file (byte 0 is not UTF-8 text)"]


def test_a_missing_or_corrupt_dataset_is_one_line_before_ray_starts(tmp_path, capsys, monkeypatch):
    import ttnpb.execution

    def no_ray(*args, **kwargs):
        raise AssertionError("Ray started for a bad dataset")

    monkeypatch.setattr(ttnpb.execution, "RayExecutor", no_ray)
    assert main(["sweep", str(write(tmp_path, GOOD)), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert re.match(r"ttnpb: error: .*sweep.yaml: dataset: .*train.h5: no such file$", err[0])
    (tmp_path / "train.h5").write_bytes(b"not hdf5")
    assert main(["sweep", str(write(tmp_path, GOOD)), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a readable HDF5 file" in err[0]
    assert not (tmp_path / "out" / "tune").exists()


def test_a_sweep_folder_of_another_config_is_refused_and_the_same_config_resumes(tmp_path, capsys,
                                                                                 monkeypatch):
    import ttnpb.execution
    from model_data import make_trials, write_dataset
    from ttnpb.experiments import sweep

    write_dataset(tmp_path / "train.h5", make_trials(steps=20)[:2])
    started = []
    monkeypatch.setattr(ttnpb.execution, "RayExecutor", lambda *a, **k: started.append(1) or _NoRay())
    monkeypatch.setattr(sweep, "run_sweep", lambda config, out: Path(out) / "results.csv")
    out = tmp_path / "out"
    config = load_sweep_config(write(tmp_path, GOOD))
    (out / "tune" / "sweep").mkdir(parents=True)
    (out / sweep.RECORD).write_text(sweep._record_text(config))
    assert main(["sweep", str(tmp_path / "sweep.yaml"), "--out", str(out)]) == 0  # the same config resumes
    changed = {**GOOD, "search": {"train.pb_lr": {"grid": [0.003, 0.03]}}}
    assert main(["sweep", str(write(tmp_path, changed)), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds a sweep started with another config" in err[-1] and "new --out" in err[-1]
    assert started == [1]


class _NoRay:
    def shutdown(self):
        pass
