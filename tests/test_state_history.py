"""Observation history: the action head reads the current state and those of the policy's previous calls
(`temporal.state_history`), the same in training windows, `ControlPolicy`, the policy server and exports."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from conftest import write_synthetic_dataset
from enfold import Enfold, get_preset
from enfold.data.lerobot import LeRobotDataset
from enfold.data.stats import Normalizer
from enfold.data.windows import EnfoldWindows, collate_windows, window_indices
from enfold.history import StateHistory
from enfold.models.text_encoder import build_text_encoder
from enfold.policy import ControlPolicy
from enfold.serve import PolicyServer
from enfold.serve.mapping import ObservationMapping, RequestError

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

HISTORY = 3


def history_config(k: int = HISTORY):
    config = get_preset("tiny")
    return config.replace(temporal=dataclasses.replace(config.temporal, state_history=k))


def test_window_indices_hold_the_states_of_earlier_replans():
    idx = window_indices(20, 50, 16, 128, 16, state_history=3, history_stride=8)
    assert idx.states.tolist() == [4, 12, 20]  # oldest first, replan_steps apart
    assert window_indices(5, 50, 16, 128, 16, 3, 8).states.tolist() == [0, 0, 5]  # clamped to the episode's start
    assert window_indices(5, 50, 16, 128, 16).states.tolist() == [5]  # the default: the current state alone


def test_config_refuses_an_empty_history():
    with pytest.raises(ValueError, match="state_history must be at least 1"):
        history_config(0)
    assert history_config().state_input_dim == 3 * 4 and get_preset("tiny").state_input_dim == 4


def test_windows_concatenate_the_history_and_train(tmp_path, text_encoder):
    write_synthetic_dataset(tmp_path / "ds")
    dataset, config = LeRobotDataset(tmp_path / "ds"), history_config()
    windows, plain = EnfoldWindows(dataset, config), EnfoldWindows(dataset, get_preset("tiny"))
    episode = dataset.episode(1)
    for t in (0, 3, 17, episode.length - 1):
        expected = [plain[episode.start + max(t - 8 * j, 0)]["state"] for j in (2, 1, 0)]
        assert torch.equal(windows[episode.start + t]["state"], torch.cat(expected)), t
    unlabelled = EnfoldWindows(dataset, config, labelled=False)[episode.start + 5]
    assert unlabelled["state"].shape == (HISTORY * 4,)
    batch = collate_windows([windows[i] for i in (0, 30, 60)])
    torch.manual_seed(0)
    model = Enfold(config, text_encoder=text_encoder)
    assert model.action_head.state_proj.in_features == HISTORY * 4
    losses = model.compute_losses(batch)
    losses.total.backward()
    assert torch.isfinite(losses.total) and model.action_head.state_proj.weight.grad.abs().sum() > 0
    short = dataclasses.replace(batch, state=batch.state[:, :4])
    with pytest.raises(ValueError, match="3 states of 4 concatenated, oldest first"):
        model.compute_losses(short)


def test_state_history_repeats_the_first_state_then_shifts():
    history = StateHistory(3)
    a, b, c, d = (np.full((2, 4), v, np.float32) for v in (1, 2, 3, 4))
    np.testing.assert_array_equal(history.extend(a), np.concatenate([a, a, a], 1))
    np.testing.assert_array_equal(history.extend(b), np.concatenate([a, a, b], 1))
    np.testing.assert_array_equal(history.extend(c), np.concatenate([a, b, c], 1))
    np.testing.assert_array_equal(history.extend(d), np.concatenate([b, c, d], 1))
    with pytest.raises(ValueError, match="call reset\\(\\)"):
        history.extend(a[:1])
    history.reset()
    np.testing.assert_array_equal(history.extend(d[:1]), np.concatenate([d[:1]] * 3, 1))
    assert StateHistory(1).extend(a) is a
    with pytest.raises(ValueError, match="at least the current state"):
        StateHistory(0)


@pytest.fixture(scope="module")
def history_export(tmp_path_factory):
    config = history_config()
    torch.manual_seed(0)
    directory = tmp_path_factory.mktemp("history") / "control"
    model = Enfold(config, components=("encoder", "action_head"), text_encoder=build_text_encoder(config.text))
    with torch.no_grad():  # a state projection that the states visibly move
        model.action_head.state_proj.weight.normal_(0, 3.0)
    model.save_pretrained(directory)
    stats = {
        config.data.state_key: {"mean": np.zeros(4, np.float32), "std": np.ones(4, np.float32)},
        config.data.action_key: {"mean": np.zeros(4, np.float32), "std": np.ones(4, np.float32)},
    }
    Normalizer("mean_std", stats).save(directory / "norm_stats.json")
    return directory


def observation(state: float) -> dict:
    image = np.full((64, 64, 3), 90, np.uint8)
    return {"views": {"scene": image, "gripper": image}, "state": np.full(4, state, np.float32), "instruction": "go"}


def direct_chunk(policy: ControlPolicy, states: list[float]) -> np.ndarray:
    """The chunk of the last state with exactly `states` (oldest first) as the action head's state input."""
    obs = observation(states[-1])
    stacked = np.concatenate([np.full(4, s, np.float32) for s in states])[None]
    views = {k: torch.from_numpy(v[None]) for k, v in obs["views"].items()}
    with torch.no_grad():
        chunk = policy.model.act({"views": views, "state": torch.from_numpy(stacked)}, "go")
    return policy.processor.actions(chunk.float().numpy())[0]


def test_policy_reads_its_previous_calls_and_reset_forgets_them(history_export):
    policy = ControlPolicy.load(history_export)
    assert policy.state_history == HISTORY
    first = policy.infer(observation(0.5))
    np.testing.assert_allclose(first, direct_chunk(policy, [0.5, 0.5, 0.5]), atol=1e-6)
    policy.infer(observation(-1.0))
    third = policy.infer(observation(2.0))
    np.testing.assert_allclose(third, direct_chunk(policy, [0.5, -1.0, 2.0]), atol=1e-6)
    assert not np.allclose(third, direct_chunk(policy, [2.0, 2.0, 2.0]), atol=1e-3)  # the history matters
    policy.reset()
    np.testing.assert_allclose(policy.infer(observation(2.0)), direct_chunk(policy, [2.0, 2.0, 2.0]), atol=1e-6)


def test_server_keeps_one_history_per_connection(history_export):
    policy = ControlPolicy.load(history_export)
    with PolicyServer(policy, port=0, rate_limit=None).start() as server:
        one = WebsocketClientPolicy(host="127.0.0.1", port=server.port)
        two = WebsocketClientPolicy(host="127.0.0.1", port=server.port)
        assert one.get_server_metadata()["state_history"] == HISTORY
        one.infer(observation(0.5))
        two.infer(observation(-2.0))  # another robot: it does not enter the first connection's history
        reply = one.infer(observation(1.0))["actions"]
        np.testing.assert_allclose(reply, direct_chunk(policy, [0.5, 0.5, 1.0]), atol=1e-6)
        # an episode's first request says so: the connection's history starts over
        reply = one.infer({**observation(1.5), "reset": True})["actions"]
        np.testing.assert_allclose(reply, direct_chunk(policy, [1.5, 1.5, 1.5]), atol=1e-6)
        reply = two.infer(observation(1.0))["actions"]
        np.testing.assert_allclose(reply, direct_chunk(policy, [-2.0, -2.0, 1.0]), atol=1e-6)
        with pytest.raises(RuntimeError, match="'reset' must be a boolean"):
            two.infer({**observation(1.0), "reset": 3})


def test_mapping_reads_the_episode_start():
    mapping = ObservationMapping()
    assert mapping.starts_episode({"reset": True}) and not mapping.starts_episode({"reset": np.bool_(False)})
    assert not mapping.starts_episode({}) and not ObservationMapping(reset=None).starts_episode({"reset": True})
    assert ObservationMapping.from_dict({"reset": "episode/start"}).starts_episode({"episode": {"start": True}})
    with pytest.raises(RequestError, match="must be a boolean"):
        mapping.starts_episode({"reset": "yes"})
    with pytest.raises(ValueError, match="two roles"):
        ObservationMapping(seed="x", reset="x")


def test_onnx_export_takes_the_history(history_export, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    from enfold.serve.export import export_onnx

    manifest = export_onnx(history_export, tmp_path / "onnx", euler_steps=2)  # checks ONNX against PyTorch itself
    head = ort.InferenceSession(str(tmp_path / "onnx" / "action_head.onnx"), providers=["CPUExecutionProvider"])
    state = next(i for i in head.get_inputs() if i.name == "state")
    assert state.shape[-1] == HISTORY * 4 and "3 states, oldest first" in json.dumps(manifest)
