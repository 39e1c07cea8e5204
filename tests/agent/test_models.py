"""Models: shapes, recurrent state carry, parameter counts, wiring."""

from __future__ import annotations

import copy

import pytest
import torch

from common.agent.models import NCPQNet, PaperCNN, RowwiseQNet, build_model, make_wiring, ncp_head_params
from common.config import ModelConfig

ALL = ["ncp", "cfc", "lstm", "gru", "rnn", "rowwise"]


def frames(b: int, t: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, t, 85, 85), dtype=torch.uint8, generator=g)


def test_cnn_gives_80_features() -> None:
    cnn = PaperCNN()
    assert cnn.out_shape == (20, 2, 2) and cnn.out_features == 80


@pytest.mark.parametrize("name", ALL)
def test_output_shapes(name: str) -> None:
    model = build_model(ModelConfig(name=name))
    q, state = model(frames(3, 5), model.initial_state(3))
    assert q.shape == (3, 5, 3) and q.dtype == torch.float32
    assert state.shape == (3, model.state_size)
    assert torch.isfinite(q).all()


@pytest.mark.parametrize("name", ALL)
def test_stepping_one_frame_at_a_time_equals_the_sequence(name: str) -> None:
    model = build_model(ModelConfig(name=name)).eval()
    obs = frames(2, 7, seed=1)
    with torch.no_grad():
        q_seq, s_seq = model(obs, model.initial_state(2))
        state, q_steps = model.initial_state(2), []
        for t in range(7):
            q_t, state = model(obs[:, t : t + 1], state)
            q_steps.append(q_t)
    torch.testing.assert_close(torch.cat(q_steps, dim=1), q_seq, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(state, s_seq, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name", ["ncp", "cfc", "lstm", "gru", "rnn"])
def test_state_carries_information_over_time(name: str) -> None:
    """A recurrent head's Q at step t depends on earlier frames; the row-wise one does not."""
    model = build_model(ModelConfig(name=name)).eval()
    a, b = frames(1, 4, seed=2), frames(1, 4, seed=3)
    b[:, -1] = a[:, -1]  # same last frame, different history
    with torch.no_grad():
        qa, _ = model(a, model.initial_state(1))
        qb, _ = model(b, model.initial_state(1))
    assert (qa[:, -1] - qb[:, -1]).abs().max() > 1e-4


def test_rowwise_is_stateless_over_time() -> None:
    model = build_model(ModelConfig(name="rowwise")).eval()
    a, b = frames(1, 4, seed=2), frames(1, 4, seed=3)
    b[:, -1] = a[:, -1]
    with torch.no_grad():
        qa, _ = model(a, model.initial_state(1))
        qb, _ = model(b, model.initial_state(1))
    torch.testing.assert_close(qa[:, -1], qb[:, -1])


def test_rowwise_matches_the_published_parameter_count() -> None:
    """seed-code.md: CNN 2,040 (60 of them BatchNorm statistics) + LTC 5,951 = 7,991."""
    model = RowwiseQNet(ModelConfig())
    cnn_trainable = sum(p.numel() for p in model.cnn.parameters())
    bn_stats = sum(b.numel() for n, b in model.cnn.named_buffers() if "running" in n)
    assert cnn_trainable == 1980 and bn_stats == 60
    assert model.trainable_parameters() - cnn_trainable == 5951


def test_ncp_wiring_is_the_papers() -> None:
    wiring = make_wiring(ModelConfig())
    wiring.build(80)
    kinds = [wiring.get_type_of_neuron(i) for i in range(wiring.units)]
    assert kinds.count("motor") == 3 and kinds.count("command") == 8 and kinds.count("inter") == 12
    model = NCPQNet(ModelConfig())
    target = copy.deepcopy(model)  # the safe way to clone (reusing a wiring doubles synapses)
    mask = model.rnn.rnn_cell.sparsity_mask
    assert torch.equal(mask, target.rnn.rnn_cell.sparsity_mask)
    assert int(mask.sum()) == int(abs(wiring.adjacency_matrix).sum())
    assert not mask.requires_grad


@pytest.mark.parametrize("name", ["lstm", "gru", "rnn"])
def test_comparison_heads_are_sized_like_the_ncp_head(name: str) -> None:
    model = build_model(ModelConfig(name=name))
    head = model.trainable_parameters() - sum(p.numel() for p in model.cnn.parameters())
    assert abs(head - ncp_head_params(ModelConfig())) / ncp_head_params(ModelConfig()) < 0.05


def test_bad_input_shapes_are_refused() -> None:
    model = build_model(ModelConfig(name="gru"))
    with pytest.raises(ValueError, match="obs must be"):
        model(torch.zeros(2, 85, 85, dtype=torch.uint8), model.initial_state(2))
    with pytest.raises(ValueError, match="state must be"):
        model(frames(2, 1), model.initial_state(3))


@pytest.mark.parametrize("name", ALL)
@pytest.mark.parametrize("num_actions", [2, 7])
def test_one_output_per_action_of_the_scenario(name: str, num_actions: int) -> None:
    model = build_model(ModelConfig(name=name), num_actions=num_actions)
    assert model.num_actions == num_actions
    q, _ = model(frames(2, 3), model.initial_state(2))
    assert q.shape == (2, 3, num_actions)


def test_the_ncp_gets_one_motor_neuron_per_action_and_the_others_stay_matched() -> None:
    from common.agent.models import TorchRNNQNet, matched_hidden_size

    cfg = ModelConfig()
    for num_actions in (2, 3, 5, 7):
        wiring = make_wiring(cfg, num_actions)
        counts = (wiring._num_inter_neurons, wiring._num_command_neurons, wiring._num_motor_neurons)
        assert counts == (12, 8, num_actions) and wiring.output_dim == num_actions
        ncp = build_model(cfg, num_actions=num_actions)
        assert ncp.state_size == 20 + num_actions
        target = ncp_head_params(cfg, num_actions)
        for kind in ("lstm", "gru", "rnn"):
            model = build_model(ModelConfig(name=kind), num_actions=num_actions)
            assert isinstance(model, TorchRNNQNet)
            assert model.hidden_size == matched_hidden_size(kind, target, num_actions)
            head = model.trainable_parameters() - sum(p.numel() for p in model.cnn.parameters())
            assert abs(head - target) / target < 0.05, (kind, num_actions)
    assert build_model(cfg).num_actions == 3  # basic's, by default


def test_models_table_per_scenario(capsys) -> None:
    from services.cli import main

    assert main(["models", "--scenario", "deadly_corridor"]) == 0
    out = capsys.readouterr().out
    assert "12 inter/8 command/7 motor" in out and "deadly_corridor: 7 actions" in out
    assert main(["models"]) == 0
    assert "12 inter/8 command/3 motor" in capsys.readouterr().out


@pytest.mark.parametrize(
    "path",
    [
        "docs/results/ncp-3min/latest.pt",
        "docs/results/paper-condition/clean-train/runs/ncp-s0/checkpoints/latest.pt",
    ],
)
def test_the_committed_basic_checkpoints_still_load(path: str) -> None:
    from services.experiments.sources import from_checkpoint

    loaded = from_checkpoint(path)
    assert loaded.cfg.env.scenario == "basic" and loaded.model.num_actions == 3
