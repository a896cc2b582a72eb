"""The change detector and the switching estimator: CUSUM fires on a change, not on a constant stream;
after an alarm the stale transitions are dropped and the encoder re-initialises the estimate."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from ttnpb.cli import main
from ttnpb.config import ConfigError
from ttnpb.model.change import ChangeDetectorConfig, CusumDetector
from ttnpb.model.encoder import EncoderConfig, FittedEncoder, PBEncoder
from ttnpb.model.network import TTNPB, NetworkConfig
from ttnpb.model.recognition import (
    ESTIMATORS,
    PBEstimator,
    RecognitionConfig,
    SwitchingEstimator,
    make_estimator,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_no_alarm_on_a_constant_stream_of_evidence() -> None:
    detector = CusumDetector()
    rng = np.random.default_rng(0)
    # evidence of a constant surface: the two fits agree on average, with a spread and rare spikes
    evidence = rng.normal(0.0, 0.3, 5000) + (rng.random(5000) < 0.01) * 1.5
    assert [detector.update(z) for z in evidence].count(None) == 5000
    assert detector.alarms == []
    assert max(detector.statistic) < detector.config.threshold


def test_alarm_within_a_few_steps_of_a_change_with_the_change_point_estimate() -> None:
    detector = CusumDetector()
    rng = np.random.default_rng(1)
    results = [detector.update(z) for z in rng.normal(0.0, 0.3, 300)]
    assert all(r is None for r in results)
    after, steps = None, 0
    while after is None and steps < 10:  # the newest transitions fit another PB far better: z of about 2
        after = detector.update(2.0 + rng.normal(0.0, 0.3))
        steps += 1
    assert detector.alarms == [300 + steps - 1]
    assert steps <= 3 and after is not None and 1 <= after <= steps + 1
    assert detector.sum == 0.0  # the sum restarts after the alarm


def test_bad_detector_settings_are_rejected() -> None:
    for field, value in (("drift", -1.0), ("threshold", 0.0), ("recent", 0), ("rows", 0)):
        with pytest.raises(ConfigError, match=f"change_detector.{field}"):
            ChangeDetectorConfig(**{field: value})


SMALL = NetworkConfig(encoder_units=(48, 32, 24), lstm_units=24, decoder_units=(24, 32, 48))


def _network() -> TTNPB:
    torch.manual_seed(0)
    network = TTNPB(SMALL)
    with torch.no_grad():
        network.normalizer.force_mean.fill_(80.0)
        network.normalizer.force_std.fill_(40.0)
    return network.eval()


def _encoder(network: TTNPB, rmse: float = 0.05) -> FittedEncoder:
    torch.manual_seed(1)
    return FittedEncoder(PBEncoder(EncoderConfig(window=10, units=16)).eval(), network, torch.zeros(1, 2),
                         {"validation_rmse": rmse})


def _stream(n: int, level: float, seed: int) -> list[tuple[np.ndarray, ...]]:
    rng = np.random.default_rng(seed)
    return [(rng.normal(level, 5, 72), rng.normal(0, 20, 3), rng.normal(0, 30, 3), rng.normal(level, 5, 72))
            for _ in range(n)]


def _fire_at_the_next_transition(estimator: SwitchingEstimator) -> None:
    """Evidence built up far past the threshold over the last 3 steps: the next transition fires."""
    estimator.detector.sum = estimator.detector.config.threshold + 100.0
    estimator.detector._since_zero = 3


def test_the_encoder_estimate_follows_the_encoder_and_an_alarm_drops_the_stale_buffer() -> None:
    network = _network()
    encoder = _encoder(network)
    # every alarm counts as a change here: the same stream goes on, which the default's disc would set aside
    # (that confirmation is tested below)
    estimator = SwitchingEstimator(network, encoder, RecognitionConfig(confirm_change="none"), refine=False)
    for transition in _stream(40, 80.0, 0):
        estimator.add_transition(*transition)
    # the PB of the embeddings the estimator kept, each made as its transition arrived, is the encoder's
    # estimate of the buffer's newest window to the last bit (so the kept embeddings are the buffer's)
    buffer = estimator.paper.buffer()
    expected = encoder.estimate(*(buffer[k] for k in ("forces", "position", "u", "next_forces")))
    np.testing.assert_array_equal(estimator.pb, expected.astype(np.float32))
    assert estimator.n_transitions == 30  # N_max
    # the next step fires, and the change-point estimate keeps the 4 newest transitions (the 3 and this one)
    _fire_at_the_next_transition(estimator)
    estimator.add_transition(*_stream(1, 80.0, 1)[0])
    assert estimator.alarms == [40]
    assert estimator.n_transitions == 4
    buffer = estimator.paper.buffer()  # the embeddings kept are those of the 4 transitions kept
    expected = encoder.estimate(*(buffer[k] for k in ("forces", "position", "u", "next_forces")))
    np.testing.assert_array_equal(estimator.pb, expected.astype(np.float32))
    assert len(estimator.history) == 42 and len(estimator.evidence) == 41


def test_hybrid_refines_with_the_papers_update_after_n_thre_transitions() -> None:
    network = _network()
    encoder = _encoder(network)
    estimator = SwitchingEstimator(network, encoder, RecognitionConfig(lr=0.5),
                                   ChangeDetectorConfig(threshold=1e9), refine=True)  # never fires here
    stream = _stream(15, 80.0, 2)
    for transition in stream[:10]:
        estimator.add_transition(*transition)
    assert estimator.paper.updates == 0
    start = estimator.pb  # the encoder's PB of the first 10 transitions
    for transition in stream[10:]:
        estimator.add_transition(*transition)
    assert estimator.paper.updates == 5  # one update per transition beyond N_thre = 10
    assert np.linalg.norm(estimator.pb - start) > 0  # the update moved it from the encoder's start


def test_make_estimator_names_and_errors() -> None:
    network = _network()
    assert ESTIMATORS == ("paper", "encoder", "hybrid")
    assert isinstance(make_estimator("paper", network), PBEstimator)
    assert make_estimator("hybrid", network, _encoder(network)).refine
    with pytest.raises(ConfigError, match="needs a PB encoder"):
        make_estimator("encoder", network)
    with pytest.raises(ConfigError, match="estimator 'kalman'"):
        make_estimator("kalman", network)


def test_newest_errors_for_matches_the_reference_network() -> None:
    network = _network()
    folded_estimator, reference = PBEstimator(network), PBEstimator(network, folded=False)
    for transition in _stream(12, 80.0, 3):
        folded_estimator.add_transition(*transition, update=False)
        reference.add_transition(*transition, update=False)
    pbs = torch.tensor([[0.0, 0.0], [0.3, -0.2]])
    np.testing.assert_allclose(folded_estimator.newest_errors_for(pbs, 10).numpy(),
                               reference.newest_errors_for(pbs, 10).numpy(), rtol=1e-4)


@pytest.mark.parametrize("folded", [True, False], ids=["folded", "reference"])
def test_newest_errors_for_is_the_normalised_error_of_the_newest_prediction_from_the_newest_rows(
        folded: bool) -> None:
    """Written out with the network's forward: the newest ``rows`` transitions from the zero state, the
    last prediction against the last F_{t+1}, in units of each column's force_std (not all the same)."""
    torch.manual_seed(0)
    network = TTNPB(replace(SMALL, predict_change=False))
    with torch.no_grad():
        network.normalizer.force_mean.fill_(80.0)
        network.normalizer.force_std.copy_(torch.linspace(5.0, 80.0, 72))
        network.normalizer.position_std.fill_(20.0)
        network.normalizer.input_std.fill_(30.0)
        network.encoder[0].weight[:, -2:] *= 20.0  # a PB that matters
        for weight in network.lstm.parameters():
            weight.mul_(3.0)  # a state that remembers: the rows before the newest matter
    network.eval()
    estimator = PBEstimator(network, folded=folded)
    with pytest.raises(ValueError, match="at least one transition"):
        estimator.newest_errors_for(torch.zeros(1, 2), 10)
    stream = _stream(15, 80.0, 7)
    for transition in stream:
        estimator.add_transition(*transition, update=False)
    pbs = torch.tensor([[0.0, 0.0], [0.3, -0.2], [-0.5, 0.4]])
    forces, position, u, next_forces = (torch.tensor(np.stack(column), dtype=torch.float32)
                                        for column in zip(*stream, strict=True))  # (15, ...)
    std = network.normalizer.force_std
    for rows in (4, 10, 15, 40):  # 40: more than held, all 15
        first = max(0, 15 - rows)
        expected = []
        with torch.no_grad():
            for pb in pbs:
                predicted, _ = network(forces[None, first:], position[None, first:], u[None, first:],
                                       pb[None])
                expected.append(float(((predicted[0, -1] - next_forces[-1]) / std).pow(2).mean()))
        np.testing.assert_allclose(estimator.newest_errors_for(pbs, rows).numpy(), expected, rtol=1e-4)
    errors = estimator.newest_errors_for(pbs, 10).numpy()
    assert np.ptp(errors) > 0.01 * errors.max()  # the PB matters
    assert not np.allclose(estimator.newest_errors_for(pbs, 4).numpy(),
                           estimator.newest_errors_for(pbs, 15).numpy(), rtol=5e-3)  # so does the history


def test_cli_estimator_options_fail_with_one_line(tmp_path, capsys) -> None:
    from ttnpb.model.checkpoint import TrainedModel, TrialInfo, save_model
    from ttnpb.model.training import TrainConfig

    model = TrainedModel(network=_network(), pbs=torch.zeros(1, 2), trials=[TrialInfo("trial_000", "desk",
                         (10.0, 30.0))], config=TrainConfig(network=SMALL))
    path = save_model(model, tmp_path / "m.pt")
    out = str(tmp_path / "out")
    assert main(["control", "--model", str(path), "--out", out, "--pb", "online", "--estimator", "hybrid",
                 "--surface", "desk"]) == 2
    assert "no encoder for" in capsys.readouterr().err
    assert main(["recognize", "--model", str(path), "--out", out, "--compare", "--study"]) == 2
    assert "--compare and --study" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["recognize", "--model", str(path), "--out", out, "--estimator", "kalman"])
    assert "invalid choice: 'kalman'" in capsys.readouterr().err


def test_limit_to_moves_p_onto_the_ball_and_keeps_the_momentum() -> None:
    estimator = PBEstimator(_network(), RecognitionConfig(lr=0.5), initial_pb=np.array([0.3, 0.4]))
    for transition in _stream(12, 80.0, 4):
        estimator.add_transition(*transition)  # two updates: the momentum buffer is non-zero
    momentum = estimator._optimizer.state[estimator._pb]["momentum_buffer"].clone()
    center = estimator.pb + np.array([1.0, 0.0])
    assert estimator.limit_to(center, 0.25)
    np.testing.assert_allclose(np.linalg.norm(estimator.pb - center), 0.25, rtol=1e-5)
    torch.testing.assert_close(estimator._optimizer.state[estimator._pb]["momentum_buffer"], momentum)
    before = estimator.pb
    assert not estimator.limit_to(center, 0.5)  # already inside: p stays
    np.testing.assert_array_equal(estimator.pb, before)


def test_hybrid_refinement_stays_within_its_radius_of_the_encoders_window_pb() -> None:
    network = _network()
    encoder = _encoder(network)
    stream = _stream(40, 80.0, 5)
    never = ChangeDetectorConfig(threshold=1e9)  # the detector never fires here: the refinement alone
    # a large learning rate: the paper's update alone carries p far from the encoder's estimate
    newest = RecognitionConfig(lr=2.0, refine_center="window")  # the disc centred on the newest window's PB
    free = SwitchingEstimator(network, encoder, newest, never, refine_radius=1e9)
    bounded = SwitchingEstimator(network, encoder, newest, never, refine_radius=0.02)
    free_gaps, bounded_gaps = [], []
    for transition in stream:
        for estimator, gaps in ((free, free_gaps), (bounded, bounded_gaps)):
            estimator.add_transition(*transition)
            window = encoder.estimate(*estimator.paper.newest(encoder.window))
            gaps.append(float(np.linalg.norm(estimator.pb - window)))
    assert bounded.paper.updates == free.paper.updates == 30
    assert max(free_gaps) > 0.1  # unbounded, the refinement wanders off
    assert max(bounded_gaps) <= 0.02 + 1e-6
    assert max(bounded_gaps[10:]) > 0.01  # and the bounded one still refines, up to the radius


def test_hybrids_default_radius_is_twice_the_encoders_held_out_rmse() -> None:
    network = _network()
    assert SwitchingEstimator(network, _encoder(network, rmse=0.04)).refine_radius == pytest.approx(0.08)
    assert SwitchingEstimator(network, _encoder(network), refine=False).refine_radius == np.inf


def test_bad_refinement_radius_or_an_encoder_without_held_out_rmse_is_rejected() -> None:
    network = _network()
    for radius in (0.0, -1.0, float("nan")):
        with pytest.raises(ConfigError, match="refine_radius"):
            SwitchingEstimator(network, _encoder(network), refine_radius=radius)
    unmeasured = FittedEncoder(_encoder(network).encoder, network, torch.zeros(1, 2), {})
    with pytest.raises(ConfigError, match="no held-out RMSE") as error:
        make_estimator("hybrid", network, unmeasured)
    assert "\n" not in str(error.value)
    # the encoder alone needs it only for the disc an alarm must leave (the default), and says so at once
    with pytest.raises(ConfigError, match="no held-out RMSE"):
        make_estimator("encoder", network, unmeasured)
    every_alarm = RecognitionConfig(confirm_change="none")
    assert make_estimator("encoder", network, unmeasured, every_alarm).refine is False


def test_comparison_rejects_unseen_runs_no_longer_than_the_approach(tmp_path) -> None:
    from ttnpb.experiments.recognition import RecognitionError, compare_estimators
    from ttnpb.model.checkpoint import TrainedModel, TrialInfo, save_model
    from ttnpb.model.training import TrainConfig

    model = TrainedModel(network=_network(), pbs=torch.zeros(1, 2), trials=[TrialInfo("trial_000", "desk",
                         (10.0, 30.0))], config=TrainConfig(network=SMALL))
    path = save_model(model, tmp_path / "m.pt")
    with pytest.raises(RecognitionError, match="unseen_steps 20") as error:
        compare_estimators(path, tmp_path / "out", estimators=("paper",), constant_steps=300, unseen_steps=20,
                           progress=False)
    assert "\n" not in str(error.value) and not (tmp_path / "out").exists()  # nothing ran
    with pytest.raises(RecognitionError, match="^estimator 'paper': named 2 times"):
        compare_estimators(path, tmp_path / "out", estimators=("paper", "paper"), progress=False)
    assert not (tmp_path / "out").exists()


def test_hybrids_buffer_centre_holds_the_refinement_near_the_mean_of_the_encoders_window_pbs() -> None:
    network = _network()
    encoder = _encoder(network)
    never = ChangeDetectorConfig(threshold=1e9)  # the detector never fires here: the refinement alone
    estimator = SwitchingEstimator(network, encoder, RecognitionConfig(lr=2.0, refine_center="buffer"), never,
                                   refine_radius=0.02)
    window = SwitchingEstimator(network, encoder, RecognitionConfig(lr=2.0, refine_center="window"), never,
                                refine_radius=0.02)
    window_pbs, gaps_to_mean, gaps_to_newest = [], [], []
    for transition in _stream(50, 80.0, 6):
        estimator.add_transition(*transition)
        window.add_transition(*transition)
        window_pbs.append(encoder.estimate(*estimator.paper.newest(encoder.window)))
        mean = np.mean(window_pbs[-30:], axis=0)  # the newest buffer_size = 30 window PBs
        np.testing.assert_allclose(estimator.refine_center_pb(), mean, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(window.refine_center_pb(), window_pbs[-1], rtol=1e-6, atol=1e-9)
        gaps_to_mean.append(float(np.linalg.norm(estimator.pb - mean)))
        gaps_to_newest.append(float(np.linalg.norm(estimator.pb - window_pbs[-1])))
    assert estimator.paper.updates == 40
    assert gaps_to_newest[:10] == [0.0] * 10  # the encoder's PB until the update takes over
    assert max(gaps_to_mean[10:]) <= 0.02 + 1e-6  # then the disc is centred on the mean ...
    assert max(gaps_to_newest[10:]) > 0.02  # ... not on the newest window's PB
    assert not np.allclose(estimator.history, window.history)  # so the two centres give other PBs


def test_an_alarm_restarts_the_buffer_centre_from_the_windows_after_it() -> None:
    network = _network()
    encoder = _encoder(network)
    # every alarm counts (the untrained encoder maps both streams inside one disc)
    estimator = SwitchingEstimator(network, encoder, RecognitionConfig(refine_center="buffer",
                                                                       confirm_change="none"))
    for transition in _stream(40, 80.0, 7):
        estimator.add_transition(*transition)
    assert len(estimator._window_pbs) == 30
    _fire_at_the_next_transition(estimator)
    estimator.add_transition(*_stream(1, 120.0, 8)[0])
    assert estimator.alarms == [40]
    # only the window PB read after the alarm, from the transitions kept, is averaged
    np.testing.assert_allclose(estimator.refine_center_pb(),
                               encoder.estimate(*estimator.paper.newest(encoder.window)), rtol=1e-6)
    estimator.reset()
    with pytest.raises(ValueError, match="at least one transition"):
        estimator.refine_center_pb()


def test_the_run_centre_averages_every_window_pb_since_the_last_alarm() -> None:
    network = _network()
    encoder = _encoder(network)
    # every alarm counts (the untrained encoder maps both streams inside one disc)
    estimator = SwitchingEstimator(network, encoder, RecognitionConfig(refine_center="run",
                                                                       confirm_change="none"))
    window_pbs = []
    for transition in _stream(45, 80.0, 11):
        estimator.add_transition(*transition)
        window_pbs.append(encoder.estimate(*estimator.paper.newest(encoder.window)))
    # all 45, not only the newest buffer_size = 30 that the ``buffer`` centre reads
    np.testing.assert_allclose(estimator.refine_center_pb(), np.mean(window_pbs, axis=0), rtol=1e-6,
                               atol=1e-9)
    assert not np.allclose(estimator.refine_center_pb(), np.mean(window_pbs[-30:], axis=0), rtol=1e-3)
    _fire_at_the_next_transition(estimator)
    estimator.add_transition(*_stream(1, 120.0, 12)[0])
    assert estimator.alarms == [45]
    # after the alarm only the window PB read from the transitions kept is averaged
    np.testing.assert_allclose(estimator.refine_center_pb(),
                               encoder.estimate(*estimator.paper.newest(encoder.window)), rtol=1e-6)


def test_a_bad_refinement_centre_is_rejected_in_the_config_and_on_the_command_line(tmp_path, capsys) -> None:
    from ttnpb.commands.recognize import REFINE_CENTER_CHOICES, REFINE_RADIUS_CHOICES
    from ttnpb.model.recognition import REFINE_CENTERS, REFINE_RADII

    assert REFINE_CENTER_CHOICES == REFINE_CENTERS == ("window", "buffer", "run")
    assert REFINE_RADIUS_CHOICES == REFINE_RADII == ("held_out", "scatter")
    default = RecognitionConfig()
    assert (default.refine_center, default.refine_radius_from) == ("buffer", "held_out")  # today's hybrid
    with pytest.raises(ConfigError, match="recognition.refine_center = 'middle': expected one of window, "
                                          "buffer, run") as error:
        RecognitionConfig(refine_center="middle")
    assert "\n" not in str(error.value)
    with pytest.raises(ConfigError, match="recognition.refine_radius_from = 'guess': expected one of "
                                          "held_out, scatter") as error:
        RecognitionConfig(refine_radius_from="guess")
    assert "\n" not in str(error.value)
    for command in ("control", "recognize"):
        for option in ("--refine-center", "--refine-radius-from"):
            with pytest.raises(SystemExit):
                main([command, "--model", str(tmp_path / "m.pt"), "--out", str(tmp_path), option, "middle"])
            assert "invalid choice: 'middle'" in capsys.readouterr().err


def test_the_command_lines_refinement_centre_reaches_the_estimators_settings() -> None:
    import argparse

    from ttnpb.commands.recognize import recognition_config_from_args

    given = argparse.Namespace(refine_center="buffer", refine_radius_from="scatter", lr=None, momentum=0.5)
    assert recognition_config_from_args(given) == RecognitionConfig(refine_center="buffer", momentum=0.5,
                                                                    refine_radius_from="scatter")
    # control has no --lr/--momentum: the defaults, and the default centre and radius when none is given
    none = argparse.Namespace(refine_center=None, refine_radius_from=None)
    assert recognition_config_from_args(none) == RecognitionConfig()


def test_a_comparisons_records_are_kept_apart_for_other_estimator_settings(tmp_path) -> None:
    from ttnpb.experiments.recognition import _ComparisonUnit

    (tmp_path / "m.pt").write_bytes(b"model")
    (tmp_path / "m.encoder.pt").write_bytes(b"encoder")

    def key(recognition):
        return _ComparisonUnit(str(tmp_path / "m.pt"), None, ("hybrid",), "constant", "foam", 0, 300,
                               recognition=recognition).record_key("hybrid")

    assert key(None) == key(RecognitionConfig())  # None means the defaults: a rerun reuses those records
    assert key(RecognitionConfig(refine_center="window")) != key(None)
    assert "'refine_center', 'buffer'" in key(None)  # the defaults are in the key: a changed default reruns


def test_a_comparisons_records_are_kept_apart_for_another_model_encoder_or_surface(tmp_path) -> None:
    """A rerun into the same folder reuses a record only for the same model and encoder files (by
    content) and the same material: another model's records must not enter its figures."""
    from ttnpb.experiments.recognition import _ComparisonUnit

    model, encoder, surface = tmp_path / "m.pt", tmp_path / "m.encoder.pt", tmp_path / "mat.yaml"
    model.write_bytes(b"model")
    encoder.write_bytes(b"encoder")
    surface.write_text("name: mat\nfriction: 0.5\ntimeconst: 0.04\ncompliant_depth: 1.5\n")

    def key(estimator, surface="foam"):
        return _ComparisonUnit(str(model), None, (estimator,), "constant", str(surface), 0, 300
                               ).record_key(estimator)

    before = {estimator: key(estimator) for estimator in ("paper", "hybrid")}
    on_yaml = key("paper", surface)
    encoder.write_bytes(b"another encoder")
    assert key("paper") == before["paper"]  # the paper's update reads no encoder
    assert key("hybrid") != before["hybrid"]
    model.write_bytes(b"another model")
    assert key("paper") != before["paper"]
    surface.write_text("name: mat\nfriction: 0.7\ntimeconst: 0.04\ncompliant_depth: 1.5\n")
    model.write_bytes(b"model")
    assert key("paper") == before["paper"] and key("paper", surface) != on_yaml


def test_the_scatter_radius_follows_the_window_pbs_scatter_never_below_the_held_out_radius() -> None:
    network = _network()
    encoder = _encoder(network, rmse=0.001)  # a held-out radius of 0.002: the scatter sizes the disc here
    never = ChangeDetectorConfig(threshold=1e9)
    estimator = SwitchingEstimator(network, encoder, RecognitionConfig(lr=2.0, refine_center="window",
                                                                       refine_radius_from="scatter"), never)
    held_out = SwitchingEstimator(network, encoder, RecognitionConfig(lr=2.0, refine_center="window"), never)
    assert estimator.refine_radius == held_out.refine_radius == pytest.approx(0.002)
    gaps, radii = [], []
    for transition in _stream(40, 80.0, 9):
        estimator.add_transition(*transition)
        held_out.add_transition(*transition)
        window_pbs = np.stack(tuple(estimator._window_pbs))  # (n, 2) the newest window PBs
        scatter = np.sqrt(((window_pbs - window_pbs.mean(0)) ** 2).sum(1).mean())
        radii.append(estimator.current_refine_radius())
        assert radii[-1] == pytest.approx(max(0.002, 2.0 * scatter), rel=1e-6)
        gaps.append(float(np.linalg.norm(estimator.pb - window_pbs[-1])))
    assert min(radii[10:]) > 0.002  # the window PBs scatter more than the held-out RMSE here
    assert max(g - r for g, r in zip(gaps, radii, strict=True)) <= 1e-6  # held within the current radius
    assert max(gaps[10:]) > 0.002  # farther than the held-out radius would let it
    assert held_out.current_refine_radius() == held_out.refine_radius  # held_out: the fixed radius


def test_the_detectors_null_is_the_estimate_or_the_mean_of_the_window_pbs_held() -> None:
    network = _network()
    encoder = _encoder(network)
    never = ChangeDetectorConfig(threshold=1e9)  # no alarm: the evidence alone is compared
    for null in ("estimate", "center"):
        estimator = SwitchingEstimator(network, encoder, RecognitionConfig(lr=2.0, change_null=null), never,
                                       refine_radius=0.5)
        gaps = []  # the null's distance from the current estimate, each step
        for transition in _stream(40, 80.0, 10):
            pb_before, windows_before = estimator.pb, list(estimator._window_pbs)
            # the null reads what the estimator held before this transition: its PB, or the mean of the
            # window PBs (the PB itself at the first transition, when none is held yet)
            use_mean = null == "center" and windows_before
            expected_null = np.mean(windows_before, axis=0) if use_mean else pb_before
            np.testing.assert_allclose(estimator.null_pb(), expected_null, rtol=1e-6, atol=1e-9)
            gaps.append(float(np.linalg.norm(expected_null - pb_before)))
            estimator.add_transition(*transition)
            recent = encoder.estimate(*estimator.paper.newest(estimator.detector_config.recent))
            errors = estimator.paper.newest_errors_for(torch.tensor(np.stack([expected_null, recent])),
                                                       estimator.detector_config.rows)
            assert estimator.evidence[-1] == pytest.approx(float(torch.log(errors[0] / errors[1])), abs=1e-5)
        if null == "estimate":
            assert max(gaps) == 0.0
        else:  # the refined PB leaves the window PBs' mean once the update runs
            assert max(gaps[12:]) > 0.01


def _fed(config: RecognitionConfig, refine_radius: float, seed: int = 13) -> SwitchingEstimator:
    """A hybrid estimator fed 40 transitions of one stream, its detector unable to fire by itself."""
    network = _network()
    estimator = SwitchingEstimator(network, _encoder(network), config, ChangeDetectorConfig(threshold=1e9),
                                   refine_radius=refine_radius)
    for transition in _stream(40, 80.0, seed):
        estimator.add_transition(*transition)
    return estimator


def test_a_confirmed_alarm_sets_an_alternative_inside_the_disc_aside_and_keeps_the_buffer() -> None:
    config = RecognitionConfig(lr=0.5, confirm_change="disc")
    estimator = _fed(config, refine_radius=10.0)  # every PB the encoder gives lies inside this disc
    twin = _fed(config, refine_radius=10.0)  # the same, told by hand to restart from the disc's centre
    twin.paper.set_pb(twin.refine_center_pb())
    newest = _stream(1, 80.0, 14)[0]
    _fire_at_the_next_transition(estimator)
    estimator.add_transition(*newest)
    twin.add_transition(*newest)
    assert len(estimator.detector.alarms) == 1  # the detector fired ...
    assert estimator.alarms == [] and estimator.recentred == [40]  # ... and the alarm was set aside
    assert estimator.n_transitions == twin.n_transitions == 30  # the buffer kept, not cut to the newest 4
    assert len(estimator._window_pbs) == 30
    # the estimate restarted from the centre of the window PBs held before this transition, then the
    # update ran from there as every step
    np.testing.assert_allclose(estimator.pb, twin.pb, rtol=1e-6, atol=1e-9)


def test_an_alarm_outside_the_disc_or_without_confirmation_drops_the_buffer_as_before() -> None:
    newest = _stream(1, 80.0, 14)[0]
    for config, radius in ((RecognitionConfig(lr=0.5, confirm_change="disc"), 1e-6),
                           (RecognitionConfig(lr=0.5, confirm_change="none"), 10.0)):
        estimator = _fed(config, refine_radius=radius)
        assert estimator.shows_same_surface(estimator.refine_center_pb()) == (config.confirm_change == "disc")
        alternative = estimator.encoder.estimate(*estimator.paper.newest(3))
        _fire_at_the_next_transition(estimator)
        estimator.add_transition(*newest)
        assert estimator.alarms == [40] and estimator.recentred == []
        assert estimator.n_transitions == 4  # the change-point estimate's newest transitions only
        assert config.confirm_change == "none" or np.linalg.norm(alternative - estimator.pb) > 1e-6
    # the encoder alone has no refinement radius: its disc is the one hybrid would use
    network = _network()
    encoder_only = SwitchingEstimator(network, _encoder(network, rmse=0.03),
                                      RecognitionConfig(confirm_change="disc"), refine=False)
    assert encoder_only.refine_radius == np.inf
    assert encoder_only.same_surface_radius() == pytest.approx(0.06)


@pytest.mark.parametrize(("field", "choices_name", "choices", "default", "other"), [
    ("change_null", "CHANGE_NULL", ("estimate", "center"), "estimate", "center"),
    ("confirm_change", "CHANGE_CONFIRM", ("none", "disc"), "disc", "none"),
])
def test_the_detectors_settings_reject_a_bad_value_in_the_config_and_on_the_command_line(
        field, choices_name, choices, default, other, tmp_path, capsys) -> None:
    import argparse

    from ttnpb.commands import recognize
    from ttnpb.model import recognition

    # the command line's choices (no torch import) are the model's
    command_line_choices = getattr(recognize, f"{choices_name}_CHOICES")
    assert command_line_choices == getattr(recognition, f"{choices_name}S") == choices
    assert getattr(RecognitionConfig(), field) == default
    with pytest.raises(ConfigError, match=f"recognition.{field} = 'ball': expected one of "
                                          f"{', '.join(choices)}") as error:
        RecognitionConfig(**{field: "ball"})
    assert "\n" not in str(error.value)
    given = argparse.Namespace(refine_center=None, refine_radius_from=None, **{field: other})
    assert recognize.recognition_config_from_args(given) == RecognitionConfig(**{field: other})
    for command in ("control", "recognize"):
        with pytest.raises(SystemExit):
            main([command, "--model", str(tmp_path / "m.pt"), "--out", str(tmp_path),
                  f"--{field.replace('_', '-')}", "ball"])
        assert "invalid choice: 'ball'" in capsys.readouterr().err
