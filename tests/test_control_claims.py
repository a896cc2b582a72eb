"""scripts/control_claims.py: control studies judged as the report judges replicas; a study whose sign
disagrees with the others fails the spread rule; bad input is a one-line error."""

from __future__ import annotations

import json

import numpy as np
import pytest

from repo_scripts import load_script


def runs(per_seed: list[float]) -> dict:
    """One controller's entry of control.json."""
    return {"mean": float(np.mean(per_seed)), "std": float(np.std(per_seed)), "per_seed": per_seed}


def study(correct: list[float], wrong: list[float], basic: float = 1.0) -> dict:
    entry = {"basic": runs([basic] * len(correct)), "correct": runs(correct), "wrong": runs(wrong)}
    return {"task2": entry, "settings": {"surface": "foam", "seeds": len(correct)}}


def write(tmp_path, name: str, control: dict):
    folder = tmp_path / name
    folder.mkdir()
    (folder / "control.json").write_text(json.dumps(control))
    return str(folder)


def test_consistent_studies_hold_and_a_dissenting_one_is_counted(tmp_path, capsys):
    script = load_script("scripts/control_claims.py")
    studies = [write(tmp_path, f"s{i}", study([0.5, 0.52, 0.51], [0.8, 0.82, 0.79])) for i in range(3)]
    assert script.main(studies) == 0
    printed = capsys.readouterr().out
    assert "task2: Correct has the smallest E_ave: holds (holds in 3 of 3 studies)" in printed
    # a large mean difference, but one study of three reverses it: no majority of one sign beyond spread
    mixed = [write(tmp_path, "m0", study([0.5, 0.5, 0.5], [0.9, 0.9, 0.9])),
             write(tmp_path, "m1", study([0.9, 0.9, 0.9], [0.5, 0.5, 0.5])),
             write(tmp_path, "m2", study([0.9, 0.9, 0.9], [0.5, 0.5, 0.5]))]
    assert script.main(mixed) == 0
    printed = capsys.readouterr().out
    assert "task2: Correct has the smallest E_ave: does not hold (holds in 1 of 3 studies)" in printed
    assert f"{mixed[1]}: does not hold" in printed


@pytest.mark.parametrize(("content", "message"), [
    ("{not json", "cannot read a control study"),
    (json.dumps({"settings": {}}), "not a control study's results"),
    (json.dumps({"task2": [0.1, 0.2]}), "task2: expected each controller's results"),
    (json.dumps({"task2": {"correct": {"per_seed": [1.0]}}}),
     "task2.correct: expected a mean and a per_seed"),
    (json.dumps({"task2": {"correct": {"mean": 1.0, "per_seed": [1.0]}}}), "no controller claim to judge"),
])
def test_bad_studies_are_one_line_errors(tmp_path, capsys, content, message):
    script = load_script("scripts/control_claims.py")
    path = tmp_path / "control.json"
    path.write_text(content)
    with pytest.raises(SystemExit) as exit_info:
        script.main([str(path)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
