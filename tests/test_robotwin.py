"""RoboTwin 2.0 adapter against a fake TASK_ENV with RoboTwin's observation layout (SAPIEN cannot render here)."""

from __future__ import annotations

import dataclasses
import importlib
import sys
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
import torch
import yaml

from conftest import sampled_preset
from enfold import Enfold
from enfold.data.stats import Normalizer
from enfold.eval import robotwin
from enfold.models.config import TemporalConfig, ViewLayout

JOINTS = 14  # aloha-agilex: (6 joints + gripper) per arm
CAMERA_COLOURS = {"head_camera": (200, 10, 10), "left_camera": (10, 200, 10), "right_camera": (10, 10, 200)}


def robotwin_tiny_config():
    """tiny, laid out like paper-robotwin: front over the two wrist views, 14-D joints, replan 24 of 32."""
    base = sampled_preset()  # each episode's own noise stream is tested
    return base.replace(
        name="tiny-robotwin",
        views=(
            ViewLayout("front", 32, 64, 0, 0),
            ViewLayout("left_wrist", 32, 32, 32, 0),
            ViewLayout("right_wrist", 32, 32, 32, 32),
        ),
        action_head=dataclasses.replace(base.action_head, state_dim=JOINTS, action_dim=JOINTS),
        temporal=TemporalConfig(replan_steps=24),
    )


@pytest.fixture(scope="module")
def control_dir(tmp_path_factory):
    directory = tmp_path_factory.mktemp("run") / "control"
    torch.manual_seed(0)
    Enfold(robotwin_tiny_config(), components=("encoder", "action_head")).save_pretrained(directory)
    rng = np.random.default_rng(0)
    stats = {}
    for key in ("observation.state", "action"):
        mean = rng.normal(size=JOINTS).astype(np.float32)
        stats[key] = {"mean": mean, "std": np.full(JOINTS, 0.5, np.float32), "min": mean - 2.0, "max": mean + 2.0}
    Normalizer("mean_std", stats).save(directory / "norm_stats.json")
    return directory


class FakeTaskEnv:
    """RoboTwin 2.0's harness-facing surface: get_obs / get_instruction / take_action / eval_success / step_lim.

    take_action follows RoboTwin's base task: it ignores calls at the step limit or after success, counts the call,
    moves the joints to the target and sets eval_success when the task's success check passes (here: after
    `success_after` actions)."""

    def __init__(self, step_lim=100, success_after=None, instruction="beat the block with the hammer", size=(240, 320)):
        self.step_lim = step_lim
        self.success_after = success_after
        self.instruction = instruction
        self.size = size
        self.take_action_cnt = 0
        self.eval_success = False
        self.qpos = np.linspace(-0.5, 0.5, JOINTS)
        self.actions: list[np.ndarray] = []
        self.action_types: list[str] = []
        self.get_obs_calls = 0
        self.instruction_calls = 0

    def get_instruction(self):
        self.instruction_calls += 1
        return self.instruction

    def get_obs(self):
        self.get_obs_calls += 1
        h, w = self.size
        cameras = {}
        for name, colour in CAMERA_COLOURS.items():
            rgb = np.empty((h, w, 3), np.uint8)
            rgb[:] = colour
            cameras[name] = {"rgb": rgb, "intrinsic_cv": np.eye(3), "extrinsic_cv": np.zeros((3, 4))}
        return {
            "observation": cameras,
            "joint_action": {
                "left_arm": self.qpos[:6].tolist(),
                "left_gripper": float(self.qpos[6]),
                "right_arm": self.qpos[7:13].tolist(),
                "right_gripper": float(self.qpos[13]),
                "vector": self.qpos.copy(),
            },
            "endpose": {},
        }

    def take_action(self, action, action_type="qpos"):
        if self.take_action_cnt == self.step_lim or self.eval_success:
            return
        self.actions.append(np.asarray(action))
        self.action_types.append(action_type)
        self.take_action_cnt += 1
        self.qpos = np.asarray(action, dtype=np.float64)
        if self.success_after is not None and self.take_action_cnt >= self.success_after:
            self.eval_success = True


def run_episode(module, model, env):
    """RoboTwin's eval_policy loop for one episode; returns whether it succeeded."""
    module.reset_model(model)
    while env.take_action_cnt < env.step_lim:
        observation = env.get_obs()
        module.eval(env, model, observation)
        if env.eval_success:
            return True
    return False


class Recording:
    """Wraps a backend and keeps every observation it was asked about and every chunk it returned."""

    def __init__(self, backend):
        self.backend = backend
        self.observations, self.chunks, self.resets = [], [], []

    def __getattr__(self, name):  # view_shapes, state_dim, ... of the wrapped backend
        return getattr(self.backend, name)

    def infer(self, observation):
        self.observations.append(observation)
        chunk = self.backend.infer(observation)
        self.chunks.append(np.array(chunk))
        return chunk

    def reset(self, episode):
        self.resets.append(episode)
        self.backend.reset(episode)


@pytest.fixture(scope="module")
def local_model(control_dir):
    return robotwin.get_model({"control_dir": str(control_dir.parent), "device": "cpu", "seed": 0})


def recorded(model):
    recorder = Recording(model.backend)
    model.backend = recorder
    return recorder


def test_chunks_of_24_joint_targets(local_model):
    model = local_model
    rec = recorded(model)
    env = FakeTaskEnv(step_lim=100)
    assert run_episode(robotwin, model, env) is False
    assert env.take_action_cnt == 100
    # ceil(100 / 24) = 5 chunks: 4 x 24 actions + 4; one observation per chunk
    assert len(rec.chunks) == 5 == env.get_obs_calls == model.chunks
    assert all(c.shape == (32, JOINTS) for c in rec.chunks)
    executed = np.stack(env.actions)
    assert executed.shape == (100, JOINTS) and executed.dtype == np.float32
    assert set(env.action_types) == {"qpos"}
    expected = np.concatenate([c[:24] for c in rec.chunks])[:100]
    np.testing.assert_array_equal(executed, expected)  # the first 24 of each 32-step chunk, in order
    # the chunk was predicted from the state the robot was in after the previous 24 actions
    np.testing.assert_allclose(rec.observations[1]["state"], rec.chunks[0][23], rtol=1e-6)
    # actions are unnormalized and clamped to the dataset's bounds (mean +- 2)
    stats = model.backend.backend.policy.normalizer.stats["action"]
    assert np.all(executed >= stats["min"] - 1e-6) and np.all(executed <= stats["max"] + 1e-6)
    model.backend = rec.backend


def test_views_are_resized_preset_views_and_instruction_is_read(local_model):
    model = local_model
    rec = recorded(model)
    env = FakeTaskEnv(step_lim=30, instruction="stack the bowls")
    run_episode(robotwin, model, env)
    assert env.instruction_calls == 1  # read once per episode
    first = rec.observations[0]
    assert first["instruction"] == "stack the bowls"
    assert {k: v.shape for k, v in first["views"].items()} == {
        "front": (32, 64, 3),
        "left_wrist": (32, 32, 3),
        "right_wrist": (32, 32, 3),
    }
    assert all(v.dtype == np.uint8 for v in first["views"].values())
    for view, camera in robotwin.DEFAULT_CAMERAS.items():  # each view shows its own camera
        assert tuple(first["views"][view][0, 0]) == CAMERA_COLOURS[camera]
    np.testing.assert_allclose(first["state"], np.linspace(-0.5, 0.5, JOINTS), rtol=1e-6)
    assert first["state"].dtype == np.float32

    # a new episode (reset_model) reads the new episode's instruction
    env2 = FakeTaskEnv(step_lim=5, instruction="open the laptop")
    run_episode(robotwin, model, env2)
    assert rec.observations[-1]["instruction"] == "open the laptop" and env2.instruction_calls == 1
    model.backend = rec.backend


def test_reset_model_clears_episode_state_and_reseeds(control_dir):
    model = robotwin.get_model({"control_dir": str(control_dir), "device": "cpu", "policy_seed": 7})
    rec = recorded(model)
    robotwin.reset_model(model)  # the harness resets before the first episode: still episode 0
    assert model.episode == 0
    env = FakeTaskEnv(step_lim=30)
    run_episode(robotwin, model, env)  # (reset_model again inside: nothing ran yet, still episode 0)
    assert model.episode == 0 and model.instruction is not None and model.chunks == 2 and model.actions_taken == 30
    first_episode = np.stack(env.actions)
    robotwin.reset_model(model)
    assert model.instruction is None and model.chunks == 0 and model.actions_taken == 0 and model.last_chunk is None
    assert model.episode == 1 and rec.resets[-1] == 1
    env_b = FakeTaskEnv(step_lim=30)
    run_episode(robotwin, model, env_b)
    assert not np.allclose(np.stack(env_b.actions), first_episode)  # another episode, another noise stream

    # the same seed gives the same rollout in a fresh process-like policy
    again = robotwin.get_model({"control_dir": str(control_dir), "device": "cpu", "policy_seed": 7})
    env_c = FakeTaskEnv(step_lim=30)
    run_episode(robotwin, again, env_c)
    np.testing.assert_array_equal(np.stack(env_c.actions), first_episode)


def test_success_ends_the_episode_mid_chunk(local_model):
    rec = recorded(local_model)
    env = FakeTaskEnv(step_lim=400, success_after=30)
    assert run_episode(robotwin, local_model, env) is True
    assert env.take_action_cnt == 30 and len(env.actions) == 30  # no action after success
    assert len(rec.chunks) == 2 and local_model.actions_taken == 30  # 24 from chunk 1, 6 from chunk 2
    local_model.backend = rec.backend


def test_step_limit_inside_a_chunk(local_model):
    env = FakeTaskEnv(step_lim=10)
    assert run_episode(robotwin, local_model, env) is False
    assert env.take_action_cnt == 10 and env.get_obs_calls == 1


def test_replan_steps_and_cameras_from_usr_args(control_dir):
    model = robotwin.get_model(
        {
            "control_dir": str(control_dir),
            "device": "cpu",
            "replan_steps": "8",  # eval.sh overrides can arrive as strings
            "cameras": "front=head_camera,left_wrist=right_camera,right_wrist=left_camera",
        }
    )
    rec = recorded(model)
    env = FakeTaskEnv(step_lim=20)
    run_episode(robotwin, model, env)
    assert len(rec.chunks) == 3  # 8 + 8 + 4
    assert tuple(rec.observations[0]["views"]["left_wrist"][0, 0]) == CAMERA_COLOURS["right_camera"]


def test_bad_inputs_name_what_is_wrong(control_dir, local_model):
    with pytest.raises(KeyError, match="control_dir"):
        robotwin.get_model({"device": "cpu"})
    with pytest.raises(ValueError, match=r"replan_steps must be in 1\.\.32"):
        robotwin.get_model({"control_dir": str(control_dir), "device": "cpu", "replan_steps": 40})
    with pytest.raises(ValueError, match="'replan_steps' must be an integer"):
        robotwin.get_model({"control_dir": str(control_dir), "device": "cpu", "replan_steps": "many"})
    with pytest.raises(ValueError, match="backend"):
        robotwin.get_model({"control_dir": str(control_dir), "backend": "grpc"})
    with pytest.raises(KeyError, match=r"view\(s\) \['right_wrist'\]"):
        robotwin.get_model(
            {"control_dir": str(control_dir), "device": "cpu", "cameras": "front=head_camera,left_wrist=left_camera"}
        )
    env = FakeTaskEnv()
    obs = env.get_obs()
    del obs["observation"]["left_camera"]
    with pytest.raises(KeyError, match="left_camera"):
        robotwin.eval(env, local_model, obs)
    obs = env.get_obs()
    obs["joint_action"]["vector"] = np.zeros(12)
    with pytest.raises(ValueError, match="12 values; the model's state is 14-D"):
        robotwin.eval(env, local_model, obs)
    obs = env.get_obs()
    obs["observation"]["head_camera"]["rgb"] = obs["observation"]["head_camera"]["rgb"] / 255.0
    with pytest.raises(TypeError, match=r"head_camera.*uint8"):
        robotwin.eval(env, local_model, obs)
    assert env.take_action_cnt == 0


PAPER_VIEWS = {"front": (192, 320, 3), "left_wrist": (192, 160, 3), "right_wrist": (192, 160, 3)}


class FakeServerClient:
    """The openpi client surface (`get_server_metadata()`, `infer(obs) -> {"actions": ...}`, `reset()`), answering
    like `enfold serve` for paper-robotwin would: the seed of each request picks its actions."""

    instances: ClassVar[list[FakeServerClient]] = []
    views: ClassVar[dict] = {k: list(v) for k, v in PAPER_VIEWS.items()}

    def __init__(self, host="0.0.0.0", port=None, api_key=None):
        self.address = (host, port, api_key)
        self._uri = f"ws://{host}:{port}"
        self.requests, self.resets = [], 0
        FakeServerClient.instances.append(self)

    def get_server_metadata(self):
        return {
            "server": "enfold",
            "views": self.views,
            "state_dim": JOINTS,
            "action_dim": JOINTS,
            "action_horizon": 32,
        }

    def infer(self, obs):
        self.requests.append(obs)
        rng = np.random.default_rng(obs["seed"])
        return {"actions": rng.normal(size=(32, JOINTS)).astype(np.float32), "policy_timing": {"infer_ms": 1.0}}

    def reset(self):
        self.resets += 1


def test_remote_backend_over_the_openpi_client(monkeypatch, control_dir):
    import openpi_client.websocket_client_policy as wcp

    monkeypatch.setattr(wcp, "WebsocketClientPolicy", FakeServerClient)
    FakeServerClient.instances.clear()
    model = robotwin.get_model({"backend": "remote", "host": "gpu-box", "port": "8123", "api_key": "k"})
    client = FakeServerClient.instances[-1]
    assert client.address == ("gpu-box", 8123, "k")
    assert model.replan_steps == 24  # paper-robotwin's
    env = FakeTaskEnv(step_lim=50)
    run_episode(robotwin, model, env)
    sent = client.requests[0]
    assert set(sent) == {"views", "state", "instruction", "seed", "reset"} and sent["instruction"] == env.instruction
    assert [r["reset"] for r in client.requests] == [True, False, False]  # the episode starts with the first chunk
    assert {k: v.shape for k, v in sent["views"].items()} == PAPER_VIEWS  # the server's views, resized here
    assert len(client.requests) == 3 and env.take_action_cnt == 50 and client.resets >= 1
    seeds = [r["seed"] for r in client.requests]
    assert len(set(seeds)) == 3 and all(0 <= x < 2**63 for x in seeds)
    # the same policy_seed replays the same requests' seeds, so the same rollout
    again = robotwin.get_model({"backend": "remote"})
    env2 = FakeTaskEnv(step_lim=50)
    run_episode(robotwin, again, env2)
    assert [r["seed"] for r in FakeServerClient.instances[-1].requests] == seeds
    np.testing.assert_array_equal(np.stack(env2.actions), np.stack(env.actions))

    # replan steps from a control export's config.json (nothing else of it is read)
    model = robotwin.get_model({"backend": "remote", "control_dir": str(control_dir), "replan_steps": None})
    assert model.replan_steps == 24

    class Broken(FakeServerClient):
        def infer(self, obs):
            return {"error": "boom"}

    monkeypatch.setattr(wcp, "WebsocketClientPolicy", Broken)
    model = robotwin.get_model({"backend": "remote"})
    with pytest.raises(RuntimeError, match="replied without 'actions'"):
        run_episode(robotwin, model, FakeTaskEnv(step_lim=5))

    class NotEnfold(FakeServerClient):
        def get_server_metadata(self):
            return {}

    monkeypatch.setattr(wcp, "WebsocketClientPolicy", NotEnfold)
    with pytest.raises(RuntimeError, match="metadata lacks"):
        robotwin.get_model({"backend": "remote"})


def test_remote_backend_against_enfold_serve(control_dir):
    serve = pytest.importorskip("enfold.serve.server")
    from enfold.policy import ControlPolicy

    policy = ControlPolicy.load(control_dir, seed=0)
    with serve.PolicyServer(policy, port=0, warmup_steps=0) as server:
        usr_args = {"backend": "remote", "host": "127.0.0.1", "port": server.port, "replan_steps": 24}
        model = robotwin.get_model(usr_args)
        assert model.backend.view_shapes == {"front": (32, 64), "left_wrist": (32, 32), "right_wrist": (32, 32)}
        env = FakeTaskEnv(step_lim=40)
        run_episode(robotwin, model, env)
        assert env.take_action_cnt == 40 and np.stack(env.actions).shape == (40, JOINTS)
        env2 = FakeTaskEnv(step_lim=40)
        run_episode(robotwin, robotwin.get_model(usr_args), env2)  # another client, the same seeds
        np.testing.assert_array_equal(np.stack(env2.actions), np.stack(env.actions))
        stats = policy.normalizer.stats["action"]
        assert np.all(np.stack(env.actions) <= stats["max"] + 1e-6)


def test_standalone_copy_runs_without_enfold(tmp_path, monkeypatch):
    """The remote backend's deploy_policy.py is this module's file; it must import with enfold unavailable."""
    import importlib.util

    import openpi_client.websocket_client_policy as wcp

    from enfold.processor import fit_frames

    path = tmp_path / "deploy_policy.py"
    path.write_text(Path(robotwin.__file__).read_text())
    for name in [m for m in sys.modules if m == "enfold" or m.startswith("enfold.")]:
        monkeypatch.setitem(sys.modules, name, None)  # import enfold... now raises ImportError
    spec = importlib.util.spec_from_file_location("standalone_deploy_policy", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module._library_fit is None
    monkeypatch.setattr(wcp, "WebsocketClientPolicy", FakeServerClient)
    with pytest.raises(KeyError, match="replan_steps"):  # no preset to fall back on without enfold
        module.get_model({"backend": "remote"})
    model = module.get_model({"backend": "remote", "replan_steps": 24})
    env = FakeTaskEnv(step_lim=30)
    run_episode(module, model, env)
    assert env.take_action_cnt == 30
    sent = FakeServerClient.instances[-1].requests[0]["views"]
    monkeypatch.undo()
    # the standalone resize and crop are the library's (enfold.processor), pixel for pixel
    image = np.random.default_rng(0).integers(0, 256, size=(240, 320, 3), dtype=np.uint8)
    for height, width in [(192, 320), (192, 160), (37, 51), (240, 300), (200, 320)]:
        for fit in ("resize", "crop"):
            np.testing.assert_array_equal(
                module.fit_image(image, height, width, fit), fit_frames(image[None], height, width, fit)[0]
            )
        np.testing.assert_array_equal(module.resize_image(image, height, width), module.fit_image(image, height, width))
    assert tuple(sent["front"][0, 0]) == CAMERA_COLOURS["head_camera"]


def test_install_writes_an_importable_policy_package(tmp_path, control_dir, monkeypatch):
    root = tmp_path / "RoboTwin"
    (root / "policy").mkdir(parents=True)
    (root / "script").mkdir()
    assert robotwin.main(["install", str(root), "--control-dir", str(control_dir), "--replan-steps", "24"]) == 0
    target = root / "policy" / "enfold_policy"
    usr_args = yaml.safe_load((target / "deploy_policy.yml").read_text())
    assert usr_args["policy_name"] == "enfold_policy" and usr_args["control_dir"] == str(control_dir.resolve())
    assert usr_args["replan_steps"] == 24 and usr_args["device"] is None and usr_args["backend"] == "local"
    script = (target / "eval.sh").read_text()
    assert "--policy_name ${policy_name}" in script and "policy_name=enfold_policy" in script
    # RoboTwin's harness: sys.path has ./policy, then importlib.import_module(policy_name)
    monkeypatch.syspath_prepend(str(root / "policy"))
    package = importlib.import_module("enfold_policy")
    try:
        assert package.get_model is robotwin.get_model and package.eval is robotwin.eval
        assert package.reset_model is robotwin.reset_model
        model = package.get_model({**usr_args, "device": "cpu", "task_name": "beat_block_hammer", "seed": 0})
        env = FakeTaskEnv(step_lim=24)
        run_episode(package, model, env)
        assert env.take_action_cnt == 24
    finally:
        for name in [m for m in sys.modules if m == "enfold_policy" or m.startswith("enfold_policy.")]:
            del sys.modules[name]
    # the remote backend writes a standalone copy of the adapter and resolves the replan steps now
    remote_root = tmp_path / "RoboTwin-remote"
    (remote_root / "policy").mkdir(parents=True)
    (remote_root / "script").mkdir()
    assert robotwin.main(["install", str(remote_root), "--backend", "remote", "--host", "gpu-box"]) == 0
    remote = remote_root / "policy" / "enfold_policy"
    assert (remote / "deploy_policy.py").read_text() == Path(robotwin.__file__).read_text()
    remote_args = yaml.safe_load((remote / "deploy_policy.yml").read_text())
    assert remote_args["backend"] == "remote" and remote_args["replan_steps"] == 24 and remote_args["host"] == "gpu-box"

    assert robotwin.main(["install", str(root)]) == 2  # exists: refuses without --overwrite
    assert robotwin.main(["install", str(tmp_path / "nowhere")]) == 2
    with pytest.raises(ValueError, match="shadow"):
        robotwin.install(root, name="enfold", overwrite=True)
