"""scripts/pb_map_ablation.py: variants trained per data set and seed, reused on a second run, a 3-D PB
variant, and its option errors; on generated trials and one epoch."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from model_data import make_trials, write_dataset
from repo_scripts import load_script
from ttnpb.model.checkpoint import load_model

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ablation_data")
    return [str(write_dataset(folder / f"train{i}.h5", make_trials(steps=80, seed=i))) for i in range(2)]


def test_each_data_set_gets_its_seeds_and_a_second_run_reuses_the_models(datasets, tmp_path, capsys):
    script = load_script("scripts/pb_map_ablation.py")
    out = tmp_path / "ablation"
    argv = [*datasets, "--out", str(out), "--variants", "main,pb3", "--seeds", "0/5", "--epochs", "1"]
    assert script.main(argv) == 0
    results = json.loads((out / "ablation.json").read_text())
    assert {variant: sorted(cells) for variant, cells in results.items()} == {
        "main": ["data0_seed0", "data1_seed5"], "pb3": ["data0_seed0", "data1_seed5"]}
    model = load_model(out / "data1" / "pb3_seed5.pt")
    assert model.pbs.shape == (len(model.trials), 3)  # the variant's 3-D PB
    assert model.config.seed == 5 and model.config.num_threads == 1
    printed = capsys.readouterr().out
    assert "4 of 4 models to train" in printed and "| pb3 | " in printed
    stamp = (out / "data0" / "main_seed0.pt").stat().st_mtime_ns
    assert script.main(argv) == 0
    assert "0 of 4 models to train" in capsys.readouterr().out
    assert (out / "data0" / "main_seed0.pt").stat().st_mtime_ns == stamp


@pytest.mark.parametrize(("extra", "message"), [
    (["--seeds", "0/1/2"], "3 seed lists for 2 data sets"),
    (["--variants", "main,pb9"], "unknown ['pb9']"),
    (["--workers", "0"], "expected at least 1"),
])
def test_bad_options_are_one_line_errors(datasets, tmp_path, capsys, extra, message):
    script = load_script("scripts/pb_map_ablation.py")
    with pytest.raises(SystemExit) as exit_info:
        script.main([*datasets, "--out", str(tmp_path), *extra])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_the_paper_order_diagnostic_ignores_the_order_of_the_rigid_surfaces():
    script = load_script("scripts/pb_map_ablation.py")

    def metrics(pc2: dict[str, float]) -> dict:
        return {"points": [{"surface": s, "pc": [0.0, v + d]} for s, v in pc2.items() for d in (-0.01, 0.01)]}

    soft_on_top = {"desk": 0.0, "paper": -1.0, "plastic": 0.5, "foam": 2.0, "cardboard": 3.0}
    shuffled_rigid = {**soft_on_top, "desk": 0.6, "plastic": -2.0}
    soft_swapped = {**soft_on_top, "foam": 3.0, "cardboard": 2.0}
    assert script.pc2_paper_order_spearman(metrics(soft_on_top)) == pytest.approx(0.894, abs=1e-3)
    assert script.pc2_paper_order_spearman(metrics(shuffled_rigid)) == pytest.approx(0.894, abs=1e-3)
    assert script.pc2_paper_order_spearman(metrics(soft_swapped)) < 0.8
    assert np.isnan(script.pc2_paper_order_spearman(metrics({"desk": 0.0, "foam": 1.0})))


def test_run_takes_a_reproductions_replicas_seeds_and_models(datasets, tmp_path, capsys):
    script = load_script("scripts/pb_map_ablation.py")
    trained = tmp_path / "trained"
    assert script.main([*datasets, "--out", str(trained), "--variants", "main", "--seeds", "0/5",
                        "--epochs", "1"]) == 0
    run = tmp_path / "run"  # the layout of ttnpb reproduce: replica<r>/{data,model,seeds}
    for index, (dataset, seed) in enumerate(zip(datasets, (0, 5), strict=True)):
        replica = run / f"replica{index}"
        for folder in ("data", "model", "seeds"):
            (replica / folder).mkdir(parents=True)
        shutil.copy(dataset, replica / "data" / "train.h5")
        model = trained / f"data{index}" / f"main_seed{seed}.pt"
        shutil.copy(model, replica / "model" / "ttnpb.pt")
        shutil.copy(model, replica / "seeds" / f"ttnpb_seed{seed + 1}.pt")
        shutil.copy(model, replica / "seeds" / f"ttnpb_seed{seed + 1}.resume.pt")  # a checkpoint: not a model
    capsys.readouterr()
    out = tmp_path / "from_run"
    assert script.main(["--run", str(run), "--out", str(out), "--variants", "main"]) == 0
    assert "0 of 4 models to train" in capsys.readouterr().out  # main's models are the run's
    results = json.loads((out / "ablation.json").read_text())
    assert sorted(results["main"]) == ["data0_seed0", "data0_seed1", "data1_seed5", "data1_seed6"]
    with pytest.raises(SystemExit):
        script.main([datasets[0], "--run", str(run), "--out", str(out)])
    assert "the data sets or --run, not both" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        script.main(["--run", str(tmp_path / "trained"), "--out", str(out)])
    assert "no replica<r> folder in it" in capsys.readouterr().err


def test_the_pc2_column_is_the_reports_verdict() -> None:
    """The "PC2 follows softness" count uses the report's own rule (paper_claims), not a copy of it."""
    script = load_script("scripts/pb_map_ablation.py")
    order = ["desk", "paper", "plastic", "foam", "cardboard"]
    assert script.pc2_follows_softness({"pc2_softness_spearman": -0.8, "pc2_order": order}) is True
    assert script.pc2_follows_softness({"pc2_softness_spearman": 0.5, "pc2_order": order}) is False
    assert script.pc2_follows_softness({"pc2_softness_spearman": 0.9, "pc2_order": order[:2]}) is None
    assert script.pc2_follows_softness({}) is None  # no rank correlation at all
