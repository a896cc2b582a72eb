"""x_t with the pad's commanded orientation (ttnpb.model.features): the builder, training, the model file,
the MPC (folded and reference), the PB fit and recognition with such a model, and the refusals."""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import pytest
import torch

from model_data import make_trials, write_dataset
from ttnpb.arm.pose import PoseTarget
from ttnpb.cli import main
from ttnpb.config import ConfigError
from ttnpb.model.checkpoint import load_model, model_from_payload, model_payload, save_model
from ttnpb.model.config import TrainConfig
from ttnpb.model.encoder import fit_encoder, load_encoder, load_encoder_for
from ttnpb.model.features import (
    PositionFeatureError,
    RecordFeatures,
    in_effect,
    position_features,
    require_xyz,
    sequence_position_features,
    trial_position_features,
)
from ttnpb.model.network import TTNPB, NetworkConfig
from ttnpb.model.recognition import PBEstimator, PBFitError, fit_pb
from ttnpb.model.training import prepare_trials, train, train_on_trials
from ttnpb.planning.mpc import MPCPolicy
from ttnpb.planning.policies import ControllerError
from ttnpb.planning.tasks import TASK1
from ttnpb.robot.base import Observation

pytestmark = pytest.mark.usefixtures("one_torch_thread")

ORIENTED = "xyz+orientation"
SMALL = NetworkConfig(encoder_units=(32, 16), lstm_units=8, decoder_units=(16,))
TINY = TrainConfig(network=SMALL.with_position_features(ORIENTED), window=8, segment=16, batch=8, epochs=3,
                   patience=50, checkpoint_interval=0.0, num_threads=1)


def with_pose_targets(trials):
    """The generated trials with a commanded pose per step: the tilt swings with the path (as it does on a
    curved sheet), roll ±8°, pitch ±3° [deg]."""
    out = []
    for trial in trials:
        t = np.arange(len(trial))
        targets = np.zeros((len(trial), 5))
        targets[:, :3] = trial.position
        targets[:, 3] = 8.0 * np.sin(2.0 * np.pi * t / 40.0)
        targets[:, 4] = 3.0 * np.cos(2.0 * np.pi * t / 40.0)
        out.append(replace(trial, pose_targets=targets, attrs=dict(trial.attrs)))
    return out


@pytest.fixture(scope="module")
def oriented(tmp_path_factory):
    """A tiny model trained with orientation features from a dataset file, and the trials."""
    folder = tmp_path_factory.mktemp("oriented")
    trials = with_pose_targets(make_trials(steps=80))
    dataset = write_dataset(folder / "train.h5", trials)
    model = train(dataset, folder / "ttnpb.pt", TINY, progress=False)
    return model, trials, folder / "ttnpb.pt", dataset


def test_the_builder_appends_the_pose_target_in_effect_at_each_step() -> None:
    hand = np.array([[190.0, 1.0, 20.0], [191.0, 2.0, 19.0], [192.0, 3.0, 18.0]])  # (3, 3) [mm]
    sent = np.array([[190, 1, 20, 4.0, -1.0], [191, 2, 19, 5.0, -2.0], [192, 3, 18, 6.0, -3.0]])  # (3, 5)
    np.testing.assert_array_equal(position_features("xyz", hand), hand.astype(np.float32))
    # the target sent at t-1 is in effect while F_t is measured; row 0 takes the first one sent
    np.testing.assert_array_equal(in_effect(sent), sent[[0, 0, 1]])
    x = sequence_position_features(ORIENTED, hand, sent, where="test")
    assert x.shape == (3, 5) and x.dtype == np.float32
    np.testing.assert_array_equal(x[:, :3], hand)
    np.testing.assert_array_equal(x[:, 3:], [[4.0, -1.0], [4.0, -1.0], [5.0, -2.0]])
    # online, record by record, the same rows
    online = RecordFeatures(ORIENTED)
    np.testing.assert_array_equal(np.stack([online(h, s) for h, s in zip(hand, sent, strict=True)]), x)
    online.reset()
    np.testing.assert_array_equal(online(hand[2], sent[2]), [192, 3, 18, 6.0, -3.0])
    # the xyz features ignore the pose targets, so a recording without them is fine
    np.testing.assert_array_equal(sequence_position_features("xyz", hand, None, where="test"), hand)


def test_the_builder_refuses_missing_or_unknown_inputs_with_one_line() -> None:
    hand = np.zeros((4, 3))
    with pytest.raises(PositionFeatureError, match="log.npz: position features 'xyz\\+orientation' need the "
                                                   "commanded pose"):
        sequence_position_features(ORIENTED, hand, None, where="log.npz")
    sent = np.zeros((4, 5))
    sent[2, 3] = np.nan  # not recorded (as a LeRobot import or the hardware's true pose)
    with pytest.raises(PositionFeatureError, match="not finite at step 3"):
        sequence_position_features(ORIENTED, hand, sent, where="log.npz")
    with pytest.raises(PositionFeatureError, match="pose target has shape \\(4, 3\\)"):
        position_features(ORIENTED, hand, np.zeros((4, 3)))
    with pytest.raises(PositionFeatureError, match="position features 'xy'"):
        position_features("xy", hand)
    trial = make_trials(steps=20)[0]
    trial.attrs["file"] = "old.h5"
    with pytest.raises(PositionFeatureError, match="^old.h5: trial_000: .*not recorded$"):
        trial_position_features(ORIENTED, trial)
    with pytest.raises(PositionFeatureError, match="the PB encoder supports only .*'xyz\\+orientation'"):
        require_xyz(SMALL.with_position_features(ORIENTED), "the PB encoder")
    require_xyz(SMALL, "the PB encoder")  # xyz passes


def test_the_network_config_names_its_features_and_checks_their_width() -> None:
    assert NetworkConfig().position_features == "xyz" and NetworkConfig().n_position == 3
    oriented = NetworkConfig().with_position_features(ORIENTED)
    assert oriented.n_position == 5 and oriented.x_width == 5
    assert NetworkConfig(position_features=ORIENTED, n_position=5) == oriented
    with pytest.raises(ConfigError, match="network.n_position = 3: expected 5"):
        NetworkConfig(position_features=ORIENTED, n_position=3)
    with pytest.raises(ConfigError, match="network.position_features = 'normal'"):
        NetworkConfig(position_features="normal")
    network = TTNPB(oriented)
    assert network.encoder[0].in_features == 72 + 5 + 3 + 2
    assert network.normalizer.position_mean.shape == (5,)


def test_training_with_orientation_reads_the_commanded_tilt_and_round_trips(oriented, tmp_path) -> None:
    model, trials, path, _ = oriented
    assert model.network.config.position_features == ORIENTED
    # the normaliser saw the commanded roll and pitch (their spread: sin/cos of 8° and 3° amplitude)
    std = model.network.normalizer.position_std
    assert std.shape == (5,) and 4.0 < float(std[3]) < 7.0 and 1.5 < float(std[4]) < 2.6
    loaded = load_model(path)
    assert loaded.network.config == model.network.config
    assert loaded.config.network.position_features == ORIENTED
    seq = prepare_trials(trials[:1], 0.2, position_features=ORIENTED)[0]
    assert seq.position.shape == (len(trials[0]), 5)
    pb = loaded.pbs[:1]
    with torch.no_grad():
        a, _ = model.network(seq.forces[None], seq.position[None], seq.inputs[None], pb)
        b, _ = loaded.network(seq.forces[None], seq.position[None], seq.inputs[None], pb)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    # the orientation does enter the prediction
    tilted = seq.position.clone()
    tilted[:, 3] += 10.0
    with torch.no_grad():
        c, _ = loaded.network(seq.forces[None], tilted[None], seq.inputs[None], pb)
    assert (c - a).abs().max() > 1e-3
    save_model(loaded, tmp_path / "again.pt")
    assert load_model(tmp_path / "again.pt").network.config.n_position == 5


def test_a_model_file_from_before_the_field_loads_as_xyz(oriented) -> None:
    model, *_ = oriented
    payload = model_payload(model)
    old_network = {k: v for k, v in payload["config"]["network"].items() if k != "position_features"}
    payload["config"]["network"] = {**old_network, "n_position": 3}  # as written before the field existed
    payload["state_dict"] = TTNPB(SMALL).state_dict()
    loaded = model_from_payload(payload, where="old.pt")
    assert loaded.network.config.position_features == "xyz" and loaded.network.config.n_position == 3


def test_the_mpc_builds_x_from_the_last_pose_target_folded_and_reference_alike(oriented) -> None:
    model, *_ = oriented
    pb = model.pbs_numpy()[0]
    rng = np.random.default_rng(3)
    forces = rng.normal(100.0, 20.0, size=(24, 3))

    def observation(roll: float) -> Observation:
        return Observation(forces=forces, joint_angles=np.zeros(6),
                           hand_position=np.array([190.0, 5.0, 20.0]), joint_targets=np.zeros(6),
                           pose_target=PoseTarget(190.0, 5.0, 20.0, roll, -2.0), time=0.0)

    network = copy.deepcopy(model.network).double()  # float64: round-off cannot tip a step-size choice
    chosen = {}
    for folded in (True, False):
        policy = MPCPolicy(network, TASK1, pb=pb, folded=folded)
        obs = observation(4.0)
        policy.reset(obs)
        u0 = policy(0, obs)
        u1 = policy(1, observation(6.0))
        chosen[folded] = (u0, u1)
        assert np.all(np.isfinite(u1))
        # the planning loss depends on the commanded roll of the observation
        plans = torch.zeros(1, policy.planner.horizon, 3, dtype=policy.dtype)
        with torch.no_grad():
            flat, tilted = (float(policy.sequence_loss(observation(r))(plans)) for r in (0.0, 12.0))
        assert flat != pytest.approx(tilted, rel=1e-6)
    np.testing.assert_allclose(chosen[True][0], chosen[False][0], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(chosen[True][1], chosen[False][1], rtol=1e-9, atol=1e-9)


def test_recognition_and_the_pb_fit_take_the_features_and_refuse_without_them(oriented) -> None:
    model, trials, *_ = oriented
    estimator = PBEstimator(model.network)
    x = trial_position_features(model.network.config, trials[0])  # (T, 5)
    for t in range(12):
        estimator.observe(trials[0].flat_forces[t], x[t], trials[0].inputs[t])
    assert estimator.updates > 0
    with pytest.raises(ValueError, match="x_t has 3 values, the model's position features "
                                         "'xyz\\+orientation' have 5"):
        estimator.observe(trials[0].flat_forces[12], trials[0].position[12], trials[0].inputs[12])
    fit = fit_pb(model, trials[0], max_iter=5)
    assert np.all(np.isfinite(fit.pb))
    log = {"forces": trials[0].forces, "positions": trials[0].position, "inputs": trials[0].inputs}
    with pytest.raises(PBFitError, match="no pose_targets / pose_target array"):
        fit_pb(model, log, max_iter=2)
    fit_log = fit_pb(model, {**log, "pose_target": trials[0].pose_targets}, max_iter=5)
    assert fit_log.transitions == fit.transitions


def test_the_encoder_refuses_an_orientation_model(oriented, tmp_path) -> None:
    model, trials, *_ = oriented
    with pytest.raises(PositionFeatureError, match="the PB encoder supports only models with position "
                                                   "features 'xyz'"):
        fit_encoder(model, trials)
    with pytest.raises(PositionFeatureError, match="the PB encoder"):
        load_encoder(tmp_path / "none.encoder.pt", model)
    with pytest.raises(PositionFeatureError, match="the PB encoder"):  # before looking for the file
        load_encoder_for(tmp_path / "m.pt", model)


def test_training_refuses_trials_without_commanded_pose(tmp_path) -> None:
    trials = with_pose_targets(make_trials(steps=40))
    trials[1].pose_targets = None  # read from a source that does not record it
    trials[1].attrs["file"] = "older.h5"
    with pytest.raises(PositionFeatureError, match="^older.h5: trial_001: position features "
                                                   "'xyz\\+orientation' need the commanded pose"):
        train_on_trials(trials, tmp_path / "m.pt", TINY, progress=False)
    trials[1] = with_pose_targets([trials[1]])[0]
    trials[1].pose_targets[5, 3] = np.nan
    with pytest.raises(PositionFeatureError, match="not finite at step 6"):  # sent at 5: in effect at 6
        train_on_trials(trials, tmp_path / "m.pt", TINY, progress=False)
    assert not (tmp_path / "m.pt").exists()


def test_the_command_line_trains_with_orientation_features(tmp_path, capsys) -> None:
    dataset = write_dataset(tmp_path / "train.h5", with_pose_targets(make_trials(steps=40)))
    out = tmp_path / "cli.pt"
    code = main(["train", str(dataset), "--out", str(out), "--position-features", ORIENTED, "--epochs", "1",
                 "--window", "8", "--segment", "8", "--batch", "4", "--threads", "1", "--no-progress"])
    assert code == 0, capsys.readouterr().err
    assert load_model(out).network.config.position_features == ORIENTED


def test_the_curved_study_takes_another_pb_and_refuses_one_the_model_lacks(oriented) -> None:
    from ttnpb.experiments.curved import check_curved_pb, curved_pb_choice

    _, _, path, _ = oriented
    assert curved_pb_choice("flat", "foam", "wave") == ("correct", "foam")
    assert curved_pb_choice("own", "foam", "wave") == ("correct", "foam@wave")
    assert curved_pb_choice("0.1,-0.2", "foam", "wave") == ("0.1,-0.2", None)
    check_curved_pb(str(path), "0.1,-0.2", "soft_grippy", ("wave",))
    check_curved_pb(str(path), "flat", "soft_grippy", ("wave",))
    with pytest.raises(ConfigError, match="no trained PB for 'soft_grippy@wave'"):
        check_curved_pb(str(path), "own", "soft_grippy", ("wave",))
    with pytest.raises(ControllerError, match="--pb 'felt'"):
        check_curved_pb(str(path), "felt", "soft_grippy", ("wave",))
    with pytest.raises(ConfigError, match="curved PB 'online'"):
        check_curved_pb(str(path), "online", "soft_grippy", ("wave",))


def test_the_mpc_reads_the_surface_paths_tilt_on_the_simulated_cylinder(oriented, monkeypatch) -> None:
    """End to end in the closed loop: MuJoCo, the path along a (noise-free) fitted cylinder, the MPC with
    the orientation model; x_t's orientation is the pose target the loop sent the step before."""
    import ttnpb.planning.mpc as mpc_module
    from ttnpb.config import PathConfig, WipeConfig
    from ttnpb.control.surface_path import SurfacePath
    from ttnpb.experiments.control import run_control
    from ttnpb.perception import fit_surface, path_footprint
    from ttnpb.sim.config import SimConfig
    from ttnpb.sim.materials import get_surface
    from ttnpb.sim.model_builder import place_shape
    from ttnpb.sim.shapes import get_shape

    model, *_ = oriented
    truth = place_shape(SimConfig(), get_surface("foam"), get_shape("cylinder"))
    x, y = np.meshgrid(np.arange(150.0, 230.0, 1.0), np.arange(-135.0, 8.0, 1.0))
    path = SurfacePath(fit_surface(np.column_stack([x.ravel(), y.ravel(), truth.height(x, y).ravel()]),
                                   path_footprint(PathConfig())))
    seen: list[np.ndarray] = []
    build = mpc_module.position_features

    def spy(features, hand_position, pose_target, **kwargs):  # noqa: ANN001, ANN202
        x_t = build(features, hand_position, pose_target, **kwargs)
        seen.append(x_t)
        return x_t

    monkeypatch.setattr(mpc_module, "position_features", spy)
    run = run_control(model, "foam", 1, "0.0,0.0", steps=8, seed=0, warmup=2, shape="cylinder",
                      surface_path=path)
    assert len(run.errors) == 8 and np.all(np.isfinite(run.inputs))
    x_t = np.stack(seen)  # (8, 5)
    assert x_t.shape == (8, 5)
    np.testing.assert_allclose(x_t[:, :3], run.positions, atol=1e-3)  # the hand position it logged
    start = path.start_pose(WipeConfig())
    np.testing.assert_allclose(x_t[0, 3:], [start.roll, start.pitch], atol=1e-4)  # before the first send
    assert np.ptp(x_t[:, 3]) > 0.5  # the commanded roll follows the cylinder's slope along the stroke


def test_bench_curved_refuses_a_pb_the_model_lacks_in_one_line(oriented, tmp_path) -> None:
    import subprocess
    import sys
    from pathlib import Path

    _, _, path, _ = oriented
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, str(root / "benchmarks" / "bench_curved.py"), "--model", str(path),
                           "--pb", "own", "--seeds", "1", "--shapes", "cylinder", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=120,
                          env={**__import__("os").environ, "PYTHONPATH": str(root / "src")})
    assert done.returncode == 1
    assert done.stderr.strip().splitlines() == [
        f"bench_curved: curved PB 'own': {path} has no trained PB for 'foam@cylinder' (it was trained on "
        "soft_grippy, stiff_grippy, stiff_slippery); train on that sheet (scripts/pb_map_shapes.py) or give "
        "a PB as x,y"]


def test_the_shape_map_figures_of_a_known_pb_layout() -> None:
    """scripts/pb_map_shapes.py's grouping figures on PBs placed by hand: two flat materials 1 apart, each
    curved sheet 0.5 from its own flat sheet except Plastic's, which sits on flat Foam."""
    from repo_scripts import load_script

    module = load_script("scripts/pb_map_shapes.py")
    surfaces = [name for name in ("foam", "plastic", "foam@wave", "plastic@wave") for _ in range(2)]
    pbs = np.array([[0, 0], [0, 0.02], [1, 0], [1, 0.02], [0, 0.5], [0, 0.52], [0, -0.05], [0, -0.03]], float)
    metrics = module.shape_metrics(pbs, surfaces)
    assert metrics["nearest_flat"] == {"foam@wave": "foam", "plastic@wave": "foam"}
    assert metrics["shape_shift"]["foam@wave"] == pytest.approx(0.5, abs=0.02)
    assert metrics["shape_shift"]["plastic@wave"] == pytest.approx(1.0, abs=0.05)


def test_a_baseline_with_other_position_features_is_named_as_the_mismatch():
    from ttnpb.model.features import baseline_mismatch
    from ttnpb.model.network import NetworkConfig

    xyz, oriented = NetworkConfig(), NetworkConfig(position_features="xyz+orientation")
    assert baseline_mismatch(xyz, NetworkConfig()) is None
    message = baseline_mismatch(oriented, xyz)
    assert message == ("the no-PB baseline's position features ('xyz') differ from the model's "
                       "('xyz+orientation')")
