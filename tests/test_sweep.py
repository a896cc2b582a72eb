"""The sweep YAML: what it accepts and the one-line errors for what it does not (no Ray needed; the sweep
itself runs in tests/test_ray.py)."""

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
    assert config.dataset == str((EXAMPLE.parent / "../runs/demo/data/train.h5").resolve())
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


def test_the_command_prints_one_line_for_a_bad_file(tmp_path, capsys):
    assert main(["sweep", str(write(tmp_path, "dataset: [unclosed")), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ttnpb: error: ") and "not valid YAML" in err[0]
    assert main(["sweep", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "out")]) == 2
    assert "cannot read the sweep config" in capsys.readouterr().err
