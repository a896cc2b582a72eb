"""The online PB estimator: only the PB moves, from the threshold on, over the newest 30 transitions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ttnpb.config import ConfigError
from ttnpb.data.trial import Trial
from ttnpb.model.checkpoint import TrainedModel, TrialInfo
from ttnpb.model.config import TrainConfig
from ttnpb.model.network import TTNPB, NetworkConfig
from ttnpb.model.recognition import (
    PBEstimator,
    PBFitError,
    RecognitionConfig,
    fit_pb,
    nearest_surface,
    pb_bounds,
    recording_arrays,
    surface_distances,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


SMALL = NetworkConfig(encoder_units=(48, 32, 24), lstm_units=24, decoder_units=(24, 32, 48))


def _network(seed: int = 0, pb_gain: float = 1.0) -> TTNPB:
    torch.manual_seed(seed)
    network = TTNPB(SMALL)
    with torch.no_grad():
        network.normalizer.force_mean.fill_(80.0)
        network.normalizer.force_std.fill_(40.0)
        first = network.encoder[0].weight  # (48, 72 + 3 + 3 + 2): the PB's columns are the last two
        first[:, -2:] *= pb_gain
    return network.eval()


def _transitions(n: int, seed: int = 0) -> list[tuple[np.ndarray, ...]]:
    rng = np.random.default_rng(seed)
    return [(rng.normal(80, 40, 72), rng.normal(0, 20, 3), rng.normal(0, 30, 3), rng.normal(80, 40, 72))
            for _ in range(n)]


def test_only_the_pb_changes_the_weights_stay_bit_identical() -> None:
    network = _network()
    before = {k: v.clone() for k, v in network.state_dict().items()}
    estimator = PBEstimator(network)
    for transition in _transitions(25):
        estimator.add_transition(*transition)
    assert estimator.updates == 15
    assert not np.allclose(estimator.pb, 0.0)
    for name, value in network.state_dict().items():
        assert torch.equal(value, before[name]), name
    assert all(p.grad is None for p in network.parameters())


def test_no_update_until_more_than_the_threshold_is_held() -> None:
    estimator = PBEstimator(_network(), RecognitionConfig(threshold=10))
    transitions = _transitions(11)
    for transition in transitions[:10]:
        assert estimator.add_transition(*transition) is False
    assert estimator.updates == 0
    np.testing.assert_array_equal(estimator.history, np.zeros((11, 2)))
    assert estimator.add_transition(*transitions[10]) is True
    assert estimator.updates == 1
    assert not np.array_equal(estimator.pb, np.zeros(2))
    assert estimator.history.shape == (12, 2)


def test_the_buffer_keeps_the_newest_transitions() -> None:
    estimator = PBEstimator(_network(), RecognitionConfig(buffer_size=30))
    transitions = _transitions(42)
    for transition in transitions:
        estimator.add_transition(*transition)
    buffer = estimator.buffer()
    assert estimator.n_transitions == 30 and buffer["forces"].shape == (30, 72)
    np.testing.assert_allclose(buffer["forces"][0], transitions[12][0], rtol=1e-6)
    np.testing.assert_allclose(buffer["next_forces"][-1], transitions[-1][3], rtol=1e-6)


def test_observe_pairs_consecutive_steps_into_transitions() -> None:
    estimator = PBEstimator(_network())
    steps = _transitions(4, seed=3)
    for forces, position, u, _ in steps:
        estimator.observe(forces.reshape(24, 3), position, u)
    buffer = estimator.buffer()
    assert estimator.n_transitions == 3
    np.testing.assert_allclose(buffer["forces"][1], steps[1][0], rtol=1e-6)
    np.testing.assert_allclose(buffer["next_forces"][1], steps[2][0], rtol=1e-6)
    np.testing.assert_allclose(buffer["u"][2], steps[2][2], rtol=1e-6)


def _pb_sensitive_network() -> TTNPB:
    """A small TTNPB fitted briefly to a system whose response depends on a known 2-D parameter.

    F_{t+1} = F_t + (0.5 + 0.3 p_1) (g(u) − F_t) + 20 p_2, with g(u) a fixed map of u: the PB is a given
    input here (not learned), so the fitted network depends on it clearly and smoothly.
    """
    torch.manual_seed(0)
    network = TTNPB(SMALL)
    rng = np.random.default_rng(0)
    pbs = torch.tensor([[-1.0, -1.0], [-1.0, 1.0], [1.0, -1.0], [1.0, 1.0], [0.0, 0.0], [0.5, -0.5]])
    n, steps = len(pbs), 24
    inputs = torch.as_tensor(rng.normal(0, 1, (n, steps, 3)), dtype=torch.float32)
    position = torch.as_tensor(rng.normal(0, 1, (n, steps, 3)), dtype=torch.float32)
    mixing = torch.as_tensor(rng.normal(0, 30, (3, 72)), dtype=torch.float32)
    forces = torch.zeros(n, steps + 1, 72)
    forces[:, 0] = 80.0
    for t in range(steps):
        gain = (0.5 + 0.3 * pbs[:, :1])  # (n, 1)
        target = 80.0 + inputs[:, t] @ mixing  # (n, 72)
        forces[:, t + 1] = forces[:, t] + gain * (target - forces[:, t]) + 20.0 * pbs[:, 1:]
    network.normalizer.fit(forces[:, :-1].reshape(-1, 72), position.reshape(-1, 3), inputs.reshape(-1, 3),
                           change=(forces[:, 1:] - forces[:, :-1]).reshape(-1, 72))
    optimizer = torch.optim.Adam(network.parameters(), lr=3e-3)
    for _ in range(250):
        predicted, _ = network(forces[:, :-1], position, inputs, pbs)
        loss = ((predicted - forces[:, 1:]) / 40.0).pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return network.eval()


def test_recovers_a_known_pb_from_data_the_model_generated() -> None:
    network = _pb_sensitive_network()
    true_pb = torch.tensor([[0.4, -0.3]])
    rng = np.random.default_rng(7)
    forces = torch.as_tensor(rng.normal(80, 40, (1, 30, 72)), dtype=torch.float32)
    position = torch.as_tensor(rng.normal(0, 1, (1, 30, 3)), dtype=torch.float32)
    inputs = torch.as_tensor(rng.normal(0, 1, (1, 30, 3)), dtype=torch.float32)
    with torch.no_grad():  # the model's own predictions with the true PB, from the zero state
        predicted, _ = network(forces, position, inputs, true_pb)  # (1, 30, 72)
    estimator = PBEstimator(network, RecognitionConfig(lr=0.1), initial_pb=np.array([-0.5, 0.6]))
    for t in range(30):  # every prefix from the zero state is consistent with the full sequence
        estimator.add_transition(forces[0, t].numpy(), position[0, t].numpy(), inputs[0, t].numpy(),
                                 predicted[0, t].numpy())
    for _ in range(100):  # more epochs on the full buffer, as further steps of the same data would give
        estimator.update()
    error = np.linalg.norm(estimator.pb - true_pb.numpy()[0])
    assert error < 0.05, (estimator.pb, error)
    assert estimator.losses[-1] < 0.01 * estimator.losses[0]


def test_bad_settings_are_rejected() -> None:
    with pytest.raises(ConfigError, match="recognition.threshold = 30"):
        RecognitionConfig(buffer_size=30, threshold=30)
    with pytest.raises(ConfigError, match="recognition.momentum"):
        RecognitionConfig(momentum=1.0)


def _small_network(predict_change: bool, seed: int) -> TTNPB:
    """A small TTNPB in eval mode whose PB matters (its first-layer PB columns scaled up), forces ~80."""
    config = NetworkConfig(encoder_units=(48, 32, 24), lstm_units=24, decoder_units=(24, 32, 48),
                           predict_change=predict_change)
    torch.manual_seed(seed)
    network = TTNPB(config)
    with torch.no_grad():
        network.normalizer.force_mean.fill_(80.0)
        network.normalizer.change_std.fill_(10.0)
        network.encoder[0].weight[:, -2:] *= 20.0  # a PB that matters
    return network.eval()


@pytest.mark.parametrize("predict_change", [True, False], ids=["change", "direct"])
def test_the_folded_update_gives_the_reference_pb_trajectory(predict_change: bool) -> None:
    """The default update (folded network, first layer's F, x, u part once per transition) against the
    reference (``buffer_loss`` through the network's forward and torch's SGD), over a full buffer's worth
    of transitions and more, with a learning rate and PB weights large enough that the PB moves."""
    network = _small_network(predict_change, seed=1)
    with torch.no_grad():
        network.normalizer.force_std.fill_(40.0)
        network.normalizer.input_std.fill_(30.0)
    settings = RecognitionConfig(lr=1.0)
    folded = PBEstimator(network, settings, initial_pb=np.array([0.2, -0.1]))
    reference = PBEstimator(network, settings, initial_pb=np.array([0.2, -0.1]), folded=False)
    assert folded.folded is not None and reference.folded is None
    for transition in _transitions(45, seed=4):
        assert folded.add_transition(*transition) == reference.add_transition(*transition)
    assert folded.updates == reference.updates == 35
    assert np.abs(reference.history[-1] - reference.history[0]).max() > 0.05  # the PB did move
    np.testing.assert_allclose(folded.history, reference.history, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(folded.losses, reference.losses, rtol=1e-4)


@pytest.mark.parametrize("predict_change", [True, False], ids=["change", "direct"])
def test_the_folded_loss_and_its_written_out_gradient_equal_autograd_through_buffer_loss(
        predict_change: bool) -> None:
    network = _small_network(predict_change, seed=2)
    with torch.no_grad():
        network.normalizer.force_std.copy_(20.0 + 40.0 * torch.rand(72))
    estimator = PBEstimator(network)
    for transition in _transitions(30, seed=5):
        estimator.add_transition(*transition)
    pb = torch.tensor([[0.3, -0.2]], requires_grad=True)
    loss_ref = estimator.buffer_loss(pb)
    (grad_ref,) = torch.autograd.grad(loss_ref, pb)
    loss, grad = estimator._folded_buffer_loss()(pb.detach())
    torch.testing.assert_close(loss, loss_ref.detach(), rtol=1e-5, atol=0.0)
    assert grad_ref.abs().max() > 1e-6  # the loss does depend on p
    torch.testing.assert_close(grad, grad_ref, rtol=1e-4, atol=1e-5 * float(grad_ref.abs().max()))
    no_loss, same_grad = estimator._folded_buffer_loss()(pb.detach(), with_loss=False)  # epochs 1, 2
    assert no_loss is None
    torch.testing.assert_close(same_grad, grad, rtol=0.0, atol=0.0)
    assert all(p.requires_grad for p in network.parameters())  # the network is left as it was
    assert all(p.grad is None for p in network.parameters())


def _trained_model(network: TTNPB, surface_pbs: dict[str, list[float]]) -> TrainedModel:
    trials = [TrialInfo(f"trial_{k:03d}", surface, (10.0, 30.0)) for k, surface in enumerate(surface_pbs)]
    return TrainedModel(network, torch.tensor(list(surface_pbs.values())), trials,
                        TrainConfig(network=network.config))


def _generated_recording(network: TTNPB, pb: list[float], steps: int, seed: int
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A recording (forces (1, steps, 72), position (1, steps, 3), inputs (1, steps, 3)) that ``network``
    generates with the PB ``pb``, step by step from a random F_0 under random x and u."""
    rng = np.random.default_rng(seed)
    forces = torch.as_tensor(rng.normal(80, 40, (1, steps, 72)), dtype=torch.float32)
    position = torch.as_tensor(rng.normal(0, 1, (1, steps, 3)), dtype=torch.float32)
    inputs = torch.as_tensor(rng.normal(0, 1, (1, steps, 3)), dtype=torch.float32)
    state = None
    with torch.no_grad():
        for t in range(steps - 1):
            predicted, state = network(forces[:, t : t + 1], position[:, t : t + 1], inputs[:, t : t + 1],
                                       torch.tensor([pb]), state)  # (1, 1, 72)
            forces[:, t + 1] = predicted[:, 0]
    return forces, position, inputs


def test_fit_pb_recovers_the_pb_of_a_recording_and_names_the_nearest_surface() -> None:
    network = _pb_sensitive_network()
    model = _trained_model(network, {"desk": [-0.8, 0.7], "foam": [0.6, -0.5], "paper": [0.0, 0.9]})
    true_pb = torch.tensor([[0.4, -0.3]])
    steps = 41
    forces, position, inputs = _generated_recording(network, [0.4, -0.3], steps, seed=3)  # with the true PB
    # forces as the loop records them: (24, 3) per step
    trial = Trial("new", "unknown", (10.0, 30.0), forces[0].numpy().reshape(steps, 24, 3),
                  position[0].numpy(), inputs[0].numpy())
    fit = fit_pb(model, trial)
    assert np.linalg.norm(fit.pb - true_pb.numpy()[0]) < 0.05, fit.pb
    assert fit.loss < 0.01 * fit.loss_at_zero and fit.transitions == steps - 1
    assert fit.nearest == "foam" and min(fit.distances, key=fit.distances.get) == "foam"
    # the same recording as arrays (a run's log.npz) gives the same fit
    log = {"forces": trial.forces, "positions": trial.position, "inputs": trial.inputs}
    np.testing.assert_allclose(fit_pb(model, log).pb, fit.pb, atol=1e-6)


def test_surface_distances_take_the_nearest_of_each_surfaces_trained_pbs_and_the_box_widens_the_map() -> None:
    network = _network()
    pbs = torch.tensor([[0.0, 0.0], [3.0, 4.0], [1.0, 1.0], [-2.0, 0.0]])  # desk twice, foam twice
    trials = [TrialInfo(f"trial_{k:03d}", surface, (10.0, 30.0))
              for k, surface in enumerate(("desk", "desk", "foam", "foam"))]
    model = TrainedModel(network, pbs, trials, TrainConfig(network=network.config))
    distances = surface_distances(model, np.array([3.0, 3.0]))
    assert distances == pytest.approx({"desk": 1.0, "foam": np.hypot(2.0, 2.0)})  # desk's second trial
    assert nearest_surface(model, np.array([3.0, 3.0])) == "desk"
    assert nearest_surface(model, np.array([-1.5, 0.2])) == "foam"
    # the trained PBs' box [-2, 3] x [0, 4], widened by its width on each side, or by `widening` widths
    np.testing.assert_allclose(pb_bounds(model), [[-7.0, 8.0], [-4.0, 8.0]])
    np.testing.assert_allclose(pb_bounds(model, widening=0.5), [[-4.5, 5.5], [-2.0, 6.0]])
    single = TrainedModel(network, pbs[1:2], trials[:1], TrainConfig(network=network.config))
    np.testing.assert_allclose(pb_bounds(single), [[2.0, 4.0], [3.0, 5.0]])  # zero width: widened by 1


def test_a_fit_held_at_the_edge_of_its_box_says_so() -> None:
    network = _pb_sensitive_network()
    model = _trained_model(network, {"desk": [-0.8, 0.7], "foam": [0.6, -0.5]})
    # generated with the PB (0.4, -0.3), then fitted in a box without it
    forces, position, inputs = _generated_recording(network, [0.4, -0.3], 30, seed=5)
    log = {"forces": forces[0].numpy(), "positions": position[0].numpy(), "inputs": inputs[0].numpy()}
    free = fit_pb(model, log)
    assert not free.at_bound and np.linalg.norm(free.pb - [0.4, -0.3]) < 0.1, free.pb
    held = fit_pb(model, log, bounds=np.array([[-1.0, 0.0], [-1.0, 1.0]]))
    assert held.at_bound and held.pb[0] == pytest.approx(0.0, abs=1e-6), held.pb
    assert -1.0 <= held.pb[1] <= 1.0 and held.loss > free.loss
    # of several starts the lowest loss wins, whichever comes first (one iteration each: neither moves far)
    for starts in ([[-0.8, 0.7], [0.4, -0.3]], [[0.4, -0.3], [-0.8, 0.7]]):
        short = fit_pb(model, log, starts=[np.array(s) for s in starts], max_iter=1)
        assert np.linalg.norm(short.pb - [0.4, -0.3]) < 0.1, (starts, short.pb)


def test_fit_pb_rejects_what_it_cannot_fit() -> None:
    network = _pb_sensitive_network()
    model = _trained_model(network, {"desk": [-0.8, 0.7], "foam": [0.6, -0.5]})
    good = {"forces": np.full((5, 72), 80.0), "positions": np.zeros((5, 3)), "inputs": np.zeros((5, 3))}
    with pytest.raises(PBFitError, match="no inputs / u array"):
        fit_pb(model, {k: v for k, v in good.items() if k != "inputs"})
    with pytest.raises(PBFitError, match=r"position has shape \(5, 2\)"):
        fit_pb(model, {**good, "positions": np.zeros((5, 2))})
    with pytest.raises(PBFitError, match="forces is not finite at step 3"):
        fit_pb(model, {**good, "forces": np.where(np.arange(5)[:, None] == 3, np.nan, good["forces"])})
    with pytest.raises(PBFitError, match="at least one transition"):
        fit_pb(model, {k: v[:1] for k, v in good.items()})
    with pytest.raises(PBFitError, match=r"recording: no step recorded; a PB fit needs at least one "
                                         r"transition"):  # a control log.npz of a run that stopped at once
        fit_pb(model, {"forces": np.zeros((0, 24, 3)), "positions": np.zeros((0, 3)),
                       "inputs": np.zeros((0, 3))})
    no_pb = TrainedModel(network, model.pbs, model.trials, TrainConfig(network=network.config, use_pb=False))
    with pytest.raises(PBFitError, match="without PB"):
        fit_pb(no_pb, good)


def _replica_comparison(first_seed: int, paper_switch: list, hybrid_switch: list, hybrid_alarms: dict,
                        desk: tuple, thin_counts: dict, thin_distance: float) -> dict:
    """One replica's comparison metrics (the shape compare_estimators returns), made by hand."""
    def switch(per_seed: list) -> dict:
        done = [s for s in per_seed if s is not None]
        return {"from": "desk", "to": "foam", "per_seed": per_seed, "median": None, "switched": len(done),
                "seeds": len(per_seed), "within_10": sum(s <= 10 for s in done), "alarm_delays": None}

    runs = sum(thin_counts.values())

    def row(per_seed: list, alarms: dict | None) -> dict:
        return {"switch": switch(per_seed), "false_alarms": alarms,
                "false_alarms_total": None if alarms is None else sum(map(sum, alarms.values())),
                "recentred_total": None if alarms is None else len(alarms),
                "final_distance": {"desk": {"distance": desk[0], "nearest_own": desk[1], "runs": desk[2]}},
                "unseen": {"thin_cardboard": {
                    "runs": runs, "nearest_counts": thin_counts, "distance_to_nearest": thin_distance,
                    "wander": thin_distance / 2, "nearest_changes_last_100": [1] * runs}},
                "stopped": []}

    return {"paper": row(paper_switch, None), "hybrid": row(hybrid_switch, hybrid_alarms),
            "settings": {"seeds": len(paper_switch), "first_seed": first_seed, "change_at": 60}}


def test_pooled_comparison_joins_the_replicas_runs_and_recomputes_the_summary() -> None:
    from ttnpb.experiments.recognition import pool_comparisons

    first = _replica_comparison(0, [52, None], [3, 16], {"desk": [0], "foam": [1]}, (0.2, 1.0, 1),
                                {"paper": 1}, 0.10)
    second = _replica_comparison(2, [87, 55], [6, 8], {"desk": [2], "foam": [0]}, (0.5, 0.0, 3),
                                 {"paper": 2, "cardboard": 1}, 0.30)
    pooled = pool_comparisons([first, second])
    paper, hybrid = pooled["paper"], pooled["hybrid"]
    assert paper["switch"]["per_seed"] == [52, None, 87, 55]
    assert paper["switch"]["median"] == 55.0  # of 52, 55, 87 (the seed that never switched left out)
    assert (paper["switch"]["switched"], paper["switch"]["seeds"], paper["switch"]["within_10"]) == (3, 4, 0)
    assert hybrid["switch"]["per_seed"] == [3, 16, 6, 8] and hybrid["switch"]["median"] == 7.0
    assert hybrid["switch"]["within_10"] == 3 and hybrid["switch"]["switched"] == 4
    assert paper["false_alarms"] is None and paper["false_alarms_total"] is None
    assert hybrid["false_alarms"] == {"desk": [0, 2], "foam": [1, 0]} and hybrid["false_alarms_total"] == 3
    assert hybrid["recentred_total"] == 4 and paper["recentred_total"] is None  # 2 + 2 set aside
    # means over runs: replica 0 has 1 desk run, replica 1 has 3
    assert hybrid["final_distance"]["desk"]["distance"] == pytest.approx((0.2 + 3 * 0.5) / 4)
    assert hybrid["final_distance"]["desk"]["nearest_own"] == pytest.approx(0.25)
    assert hybrid["final_distance"]["desk"]["runs"] == 4
    thin = hybrid["unseen"]["thin_cardboard"]
    assert thin["nearest_counts"] == {"paper": 3, "cardboard": 1} and thin["runs"] == 4
    assert thin["distance_to_nearest"] == pytest.approx((0.10 + 3 * 0.30) / 4)
    assert thin["wander"] == pytest.approx((0.05 + 3 * 0.15) / 4)
    assert thin["nearest_changes_last_100"] == [1, 1, 1, 1]
    assert pooled["settings"]["seeds_per_replica"] == [[0, 1], [2, 3]]
    # one replica pools to its own figures
    alone = pool_comparisons([second])["hybrid"]
    assert alone["switch"]["per_seed"] == [6, 8] and alone["switch"]["median"] == 7.0
    assert alone["false_alarms_total"] == 2


def test_recording_arrays_read_the_same_x_from_arrays_and_from_step_records_with_orientation() -> None:
    from types import SimpleNamespace

    rng = np.random.default_rng(11)
    steps = 6
    forces = rng.normal(80, 40, (steps, 24, 3))
    hand = rng.normal(0, 20, (steps, 3))
    u = rng.normal(0, 30, (steps, 3))
    sent = np.column_stack([rng.normal(0, 20, (steps, 3)), np.arange(steps) * 1.0, -np.arange(steps) * 2.0])
    # x_t: the hand position, then the roll and pitch of the target in effect (row t: sent at t - 1)
    in_effect = np.r_[0.0, np.arange(steps - 1)]  # 0, 0, 1, 2, ...
    expected_x = np.column_stack([hand, in_effect, -2.0 * in_effect])
    log = {"forces": forces, "hand_position": hand, "u": u, "pose_targets": sent}
    records = [SimpleNamespace(forces=forces[k], hand_position=hand[k], u=u[k], pose_target=sent[k])
               for k in range(steps)]
    for recording in (log, records):
        f, x, inputs = recording_arrays(recording, "xyz+orientation")
        np.testing.assert_allclose(f, forces.reshape(steps, 72), rtol=1e-6)
        np.testing.assert_allclose(x, expected_x, rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(inputs, u, rtol=1e-6)
    np.testing.assert_allclose(recording_arrays(records, "xyz")[1], hand, rtol=1e-6)  # no orientation
    without_pose = [SimpleNamespace(forces=r.forces, hand_position=r.hand_position, u=r.u) for r in records]
    with pytest.raises(PBFitError, match="need the commanded pose"):
        recording_arrays(without_pose, "xyz+orientation")
    with pytest.raises(PBFitError, match="no pose_targets / pose_target array"):
        recording_arrays({k: v for k, v in log.items() if k != "pose_targets"}, "xyz+orientation")
    with pytest.raises(PBFitError, match="expected a Trial, a mapping of arrays or step records"):
        recording_arrays([1, 2, 3])
