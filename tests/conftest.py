"""Fixtures shared by several test modules."""

import pytest
import torch


@pytest.fixture
def one_torch_thread():
    """Small matrices: one thread is fastest and keeps the shared CI cores free."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def run_cli(capsys):
    """``run_cli(*argv)``: (exit status, stderr) of ``ttnpb ARGV``; stderr must be one line (the CLI's
    errors are one line, with no traceback)."""
    from ttnpb import cli

    def run(*argv) -> tuple[int, str]:
        code = cli.main([str(a) for a in argv])
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1, err
        return code, err

    return run


@pytest.fixture
def model_file(tmp_path):
    """A small untrained TTNPB file of two trials (desk, foam), for commands refused before they run (its
    training config is short should a refusal come late)."""
    from ttnpb.model.checkpoint import TrainedModel, TrialInfo, save_model
    from ttnpb.model.config import TrainConfig
    from ttnpb.model.network import TTNPB

    torch.manual_seed(0)
    trials = [TrialInfo("trial_000", "desk", (10.0, 30.0)), TrialInfo("trial_001", "foam", (3.0, 10.0))]
    model = TrainedModel(network=TTNPB(), pbs=torch.tensor([[0.1, 0.2], [-0.3, 0.4]]), trials=trials,
                         config=TrainConfig(epochs=3))
    return save_model(model, tmp_path / "ttnpb.pt")
