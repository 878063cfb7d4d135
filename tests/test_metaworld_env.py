"""The embedded MetaWorld MT10 environment: seeding, rendered views, step contract, experts, headless GL selection."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest

from enfold.envs import rendering
from enfold.envs.metaworld import (
    DEFAULT_VIEWS,
    MT10_EXPERTS,
    MT10_TASKS,
    POST_SUCCESS_STEPS,
    RAW_OBS_DIM,
    STATE_DIM,
    MetaWorldConfig,
    MetaWorldEnv,
    expert_action,
    rollout_expert,
)

# Non-square so that a height/width mix-up shows; large enough to locate a goal marker to a pixel or two.
SIZE = (72, 96)


@pytest.fixture(scope="module")
def push_env():
    with MetaWorldEnv("push-v3", MetaWorldConfig(image_size=SIZE)) as env:
        yield env


def test_mt10_tasks_are_metaworlds_with_experts():
    import metaworld.env_dict

    assert list(MT10_TASKS) == list(metaworld.env_dict.MT10_V3)
    assert all(isinstance(text, str) and text for text in MT10_TASKS.values())
    assert set(MT10_EXPERTS) == set(MT10_TASKS)


def test_config_rejects_bad_values():
    for bad in ({"views": ()}, {"views": ("scene", "scene")}, {"views": ("top",)}, {"image_size": (0, 64)}):
        with pytest.raises(ValueError):
            MetaWorldConfig(**bad)
    with pytest.raises(ValueError):
        MetaWorldConfig(max_episode_steps=0)
    with pytest.raises(ValueError, match="unknown MetaWorld task"):
        MetaWorldEnv("reach-v2")


def test_seed_alone_determines_the_initial_state(push_env):
    first = push_env.reset(seed=3)
    trajectory = [push_env.step(np.array([0.5, -0.3, 0.2, 1.0]))[0]["raw"] for _ in range(5)]
    other = push_env.reset(seed=4)
    again = push_env.reset(seed=3)  # after other episodes, in the same env
    replay = [push_env.step(np.array([0.5, -0.3, 0.2, 1.0]))[0]["raw"] for _ in range(5)]
    with MetaWorldEnv("push-v3", MetaWorldConfig(image_size=SIZE)) as fresh:
        elsewhere = fresh.reset(seed=3)  # and in another env

    for same in (again, elsewhere):
        np.testing.assert_array_equal(same["raw"], first["raw"])
        np.testing.assert_array_equal(same["state"], first["state"])
        for view in DEFAULT_VIEWS:
            np.testing.assert_array_equal(same["views"][view], first["views"][view])
    np.testing.assert_array_equal(np.stack(replay), np.stack(trajectory))
    # raw[4:7] is the puck, raw[-3:] the goal: both are drawn from the seed.
    assert np.abs(other["raw"][4:7] - first["raw"][4:7]).max() > 1e-3
    assert np.abs(other["raw"][-3:] - first["raw"][-3:]).max() > 1e-3
    assert not np.array_equal(other["views"]["scene"], first["views"]["scene"])


def test_views_have_the_configured_shape_and_content(push_env):
    obs = push_env.reset(seed=0)
    assert set(obs["views"]) == set(DEFAULT_VIEWS)
    for view, image in obs["views"].items():
        assert image.shape == (*SIZE, 3) and image.dtype == np.uint8, view
        assert image.std() > 10, f"{view} looks blank"
    with MetaWorldEnv("reach-v3", MetaWorldConfig(views=("gripper",), image_size=(32, 40))) as env:
        views = env.reset(seed=0)["views"]
    assert list(views) == ["gripper"] and views["gripper"].shape == (32, 40, 3)


def _upright_pixel(env: MetaWorldEnv, view: str, point: np.ndarray) -> tuple[float, float]:
    """(row, col) of a world point in an upright, unmirrored picture from the view's camera, by the pinhole model.

    Upright is derived from the camera's pose alone (world up must point up in the image), independently of how the
    environment decides which cameras to turn.
    """
    camera_id = env.model.camera(env.config.camera(view)).id
    axes = env.data.cam_xmat[camera_id].reshape(3, 3)  # columns: the camera's right, up and backward, in world axes
    right, up, backward = axes.T @ (point - env.data.cam_xpos[camera_id])
    height, width = env.config.image_size
    focal = 0.5 * height / math.tan(math.radians(env.model.cam_fovy[camera_id]) / 2)
    row, col = height / 2 - focal * up / -backward, width / 2 + focal * right / -backward
    if axes[2, 1] < 0:  # the camera's up axis points below the horizon: upright is its picture turned by 180 degrees
        row, col = height - row, width - col
    return row, col


def _is_green(image: np.ndarray, row: float, col: float) -> bool:
    """Whether a pixel next to (row, col) shows the push goal marker (pure green; the fingers are cyan)."""
    r, c = int(row), int(col)
    patch = image[max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2].astype(int)
    return bool(np.any((patch[..., 1] > 100) & (patch[..., 0] < 80) & (patch[..., 2] < 80)))


def test_scene_view_is_upright_and_unmirrored(push_env):
    obs = push_env.reset(seed=0)
    goal = obs["raw"][-3:]
    row, col = _upright_pixel(push_env, "scene", goal)
    height, width = SIZE
    image = obs["views"]["scene"]
    assert 0 <= row < height and 0 <= col < width
    assert abs(col - width / 2) > 8, "goal too central to tell a mirrored picture apart; pick another seed"
    assert _is_green(image, row, col), "the goal marker is not where an upright camera sees it"
    assert not _is_green(image, row, width - col), "mirrored test position also green: the test cannot discriminate"
    assert not _is_green(image, height - row, col), "upside-down test position also green: cannot discriminate"
    # World up is image up: a point above the goal lands higher in the picture.
    assert _upright_pixel(push_env, "scene", goal + np.array([0, 0, 0.2]))[0] < row - 5


def test_cameras_aimed_at_a_point_see_it_centred_and_upright():
    target = (0.0, 0.7, 0.1)
    aimed = MetaWorldConfig(
        views=("scene", "side"),
        image_size=SIZE,
        scene_fovy=32.0,
        scene_lookat=target,
        side_fovy=24.0,
        side_lookat=target,
    )
    with MetaWorldEnv("push-v3", aimed) as env:
        obs = env.reset(seed=0)
        assert env.model.cam_pos[env._camera_ids["scene"]] == pytest.approx([0.75, 0.075, 0.7])  # where it stood
        for view in ("scene", "side"):
            row, col = _upright_pixel(env, view, np.array(target))
            assert (row, col) == (pytest.approx(SIZE[0] / 2), pytest.approx(SIZE[1] / 2)), view
            goal_row, goal_col = _upright_pixel(env, view, obs["raw"][-3:])
            assert _is_green(obs["views"][view], goal_row, goal_col), f"{view}: the goal is not where it is aimed"
            assert not _is_green(obs["views"][view], SIZE[0] - goal_row, SIZE[1] - goal_col), view  # not turned
            assert _upright_pixel(env, view, obs["raw"][-3:] + np.array([0, 0, 0.2]))[0] < goal_row - 5  # up is up
    with MetaWorldEnv("push-v3", MetaWorldConfig(views=("side",), image_size=SIZE)) as env:  # MetaWorld's corner
        obs = env.reset(seed=0)
        goal_row, goal_col = _upright_pixel(env, "side", obs["raw"][-3:])
        assert (
            0 <= goal_row < SIZE[0] and 0 <= goal_col < SIZE[1] and _is_green(obs["views"]["side"], goal_row, goal_col)
        )
    assert MetaWorldConfig.from_dict({"scene_lookat": [0.0, 0.7, 0.1]}).scene_lookat == (0.0, 0.7, 0.1)
    with pytest.raises(ValueError, match="scene_lookat must be a world point"):
        MetaWorldConfig(scene_lookat=(0.0, 0.7))
    with pytest.raises(ValueError, match="side_fovy must be in"):
        MetaWorldConfig(side_fovy=200.0)
    with pytest.raises(ValueError, match="moves with a body"):
        MetaWorldEnv("push-v3", MetaWorldConfig(scene_camera="gripperPOV", scene_lookat=(0.0, 0.7, 0.1)))
    with pytest.raises(ValueError, match="straight above or below"):
        MetaWorldEnv("push-v3", MetaWorldConfig(scene_lookat=(0.75, 0.075, 0.0)))


def test_step_returns_the_documented_values():
    with MetaWorldEnv("reach-v3", MetaWorldConfig(max_episode_steps=3)) as env:
        with pytest.raises(RuntimeError, match="reset"):
            env.step(np.zeros(4))
        reset = env.reset(seed=1)
        assert set(reset) == {"views", "state", "raw"}
        assert reset["state"].dtype == np.float32 and reset["state"].shape == (STATE_DIM,)
        assert reset["raw"].shape == (RAW_OBS_DIM,)
        np.testing.assert_allclose(reset["state"], reset["raw"][:STATE_DIM], rtol=1e-6)  # hand xyz, gripper opening
        assert 0 <= reset["state"][3] <= 1
        with pytest.raises(ValueError):
            env.step(np.zeros(3))
        results = [env.step(np.array([1.0, 0.0, 0.0, -1.0])) for _ in range(3)]
        with pytest.raises(RuntimeError, match="reset"):
            env.step(np.zeros(4))

    obs, reward, terminated, truncated, info = results[0]
    assert set(obs) == {"views", "state", "raw"} and isinstance(reward, float)
    assert terminated is False and truncated is False and isinstance(info["success"], bool)
    assert results[-1][3] is True  # truncated at max_episode_steps
    assert results[-1][0]["state"][0] > reset["state"][0]  # +x action moved the hand along +x


def test_expert_rollout_on_reach_succeeds():
    config = MetaWorldConfig()
    episode = rollout_expert("reach-v3", seed=0, config=config, progress=(steps := []).append)
    steps_taken = len(episode)
    assert episode.success and episode.first_success is not None
    assert steps_taken == episode.first_success + 1 + POST_SUCCESS_STEPS <= config.max_episode_steps
    assert len(steps) == steps_taken
    assert episode.task == "reach-v3" and episode.instruction == MT10_TASKS["reach-v3"] and episode.seed == 0
    height, width = config.image_size
    for view in config.views:
        assert episode.views[view].shape == (steps_taken, height, width, 3) and episode.views[view].dtype == np.uint8
    assert episode.state.shape == (steps_taken, STATE_DIM) and episode.state.dtype == np.float32
    assert episode.action.shape == (steps_taken, 4) and episode.action.dtype == np.float32
    assert np.abs(episode.action).max() <= 1.0
    assert episode.step_success[episode.first_success] and not episode.step_success[: episode.first_success].any()
    # The first frame is the seed's initial state.
    with MetaWorldEnv("reach-v3", config) as env:
        initial = env.reset(seed=0)
        np.testing.assert_array_equal(episode.state[0], initial["state"])
        np.testing.assert_array_equal(episode.action[0], expert_action("reach-v3", initial["raw"]))
        with pytest.raises(ValueError, match="39"):
            expert_action("reach-v3", initial["state"])
        with pytest.raises(ValueError, match="built for"):
            rollout_expert("push-v3", seed=0, env=env)


def test_noisy_rollout_labels_each_state_with_the_experts_action(monkeypatch):
    config = MetaWorldConfig(views=("scene",), image_size=(16, 16))
    with MetaWorldEnv("reach-v3", config) as env:
        clean = rollout_expert("reach-v3", seed=3, env=env)
        seen, executed = [env.reset(3)["raw"]], []
        step = env.step

        def spy(action, render=True):
            executed.append(np.asarray(action, dtype=np.float32))
            result = step(action, render)
            seen.append(result[0]["raw"])
            return result

        monkeypatch.setattr(env, "step", spy)
        noisy = rollout_expert("reach-v3", seed=3, env=env, action_noise=0.3)
        monkeypatch.undo()
        again = rollout_expert("reach-v3", seed=3, env=env, action_noise=0.3)
        np.testing.assert_array_equal(noisy.state, again.state)  # the noise is drawn from the seed
        np.testing.assert_array_equal(noisy.state[0], clean.state[0])  # the same initial state
        steps = min(len(clean), len(noisy))
        assert np.abs(noisy.state[1:steps, :3] - clean.state[1:steps, :3]).max() > 1e-3  # the noise moved the hand
        # Each label is the expert's action for the state it was recorded at; the executed action is not the label
        # (the hand's three components), and the gripper's is.
        assert len(executed) == len(noisy)
        for label, raw, applied in zip(noisy.action, seen, executed, strict=False):
            np.testing.assert_allclose(label, expert_action("reach-v3", raw), atol=1e-6)
            assert applied[3] == label[3]
        moved = [np.abs(a[:3] - lab[:3]).max() > 1e-3 for a, lab in zip(executed, noisy.action, strict=True)]
        assert np.mean(moved) > 0.9
        with pytest.raises(ValueError, match="action_noise"):
            rollout_expert("reach-v3", seed=3, env=env, action_noise=-0.1)


def test_headless_gl_respects_an_existing_choice(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "OSMesa ")
    assert rendering.configure_headless_gl() == "osmesa"


def test_headless_gl_too_late_once_mujoco_is_imported(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    assert "mujoco" in sys.modules
    with pytest.raises(rendering.HeadlessGLError, match="MUJOCO_GL"):
        rendering.configure_headless_gl()


def test_headless_gl_falls_back_then_names_what_is_missing(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    monkeypatch.delitem(sys.modules, "mujoco")  # as if mujoco were not imported yet (restored afterwards)
    monkeypatch.setitem(rendering._PROBES, "egl", lambda: "libEGL.so.1 not found (Debian package libegl1)")
    monkeypatch.setitem(rendering._PROBES, "osmesa", lambda: None)
    assert rendering.configure_headless_gl() == "osmesa"

    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.setitem(rendering._PROBES, "osmesa", lambda: "libOSMesa not found (Debian package libosmesa6)")
    with pytest.raises(rendering.HeadlessGLError) as failure:
        rendering.configure_headless_gl()
    for needed in ("libegl1", "libosmesa6", "scripts/install_system_deps.sh"):
        assert needed in str(failure.value)


def test_headless_gl_probes_this_machine():
    # The probes must agree with what actually rendered above: the selected backend reports no problem.
    import enfold.envs.metaworld as metaworld_env

    backend = metaworld_env.GL_BACKEND
    if backend in rendering.HEADLESS_BACKENDS:
        assert rendering._PROBES[backend]() is None


def test_scene_camera_zoom_and_supersampling():
    wide = MetaWorldConfig(image_size=(32, 32), scene_fovy=None)
    with MetaWorldEnv("push-v3", wide) as env:
        assert env.model.cam_fovy[env._camera_ids["scene"]] == 60.0  # MetaWorld's own corner4
        wide_view = env.reset(seed=3)["views"]["scene"]
    with MetaWorldEnv("push-v3", MetaWorldConfig(image_size=(64, 64))) as env:  # the default zoom, 2x the size
        assert MetaWorldConfig().scene_fovy == 40.0 and env.model.cam_fovy[env._camera_ids["scene"]] == 40.0
        large = env.reset(seed=3)["views"]
    with MetaWorldEnv("push-v3", MetaWorldConfig(image_size=(32, 32), render_scale=2)) as env:
        small = env.reset(seed=3)["views"]
    assert not np.array_equal(wide_view, small["scene"])  # the zoom changes the picture
    for view in DEFAULT_VIEWS:  # rendered at 2x and box-filtered: the mean of each 2x2 block, rounded
        expected = (large[view].reshape(32, 2, 32, 2, 3).astype(np.float32).mean(axis=(1, 3)) + 0.5).astype(np.uint8)
        assert small[view].shape == (32, 32, 3) and np.array_equal(small[view], expected), view
    with pytest.raises(ValueError, match="render_scale"):
        MetaWorldConfig(render_scale=0)
    with pytest.raises(ValueError, match="scene_fovy"):
        MetaWorldConfig(scene_fovy=0.0)
    assert MetaWorldConfig.from_dict({"scene_fovy": None, "image_size": [8, 8]}).image_size == (8, 8)
    with pytest.raises(ValueError, match="unknown MetaWorldConfig keys \\['zoom'\\]"):
        MetaWorldConfig.from_dict({"zoom": 2})


def test_step_without_rendering_keeps_the_simulation():
    action = np.array([0.5, -0.2, 0.1, 1.0], dtype=np.float32)
    with MetaWorldEnv("reach-v3", MetaWorldConfig(image_size=(16, 16))) as env:
        env.reset(seed=5)
        skipped = [env.step(action, render=False)[0] for _ in range(3)]
        rendered_after_skips = env.step(action)[0]
        env.reset(seed=5)
        full = [env.step(action)[0] for _ in range(4)]
    assert all(obs["views"] == {} for obs in skipped)
    for a, b in zip([*skipped, rendered_after_skips], full, strict=True):
        np.testing.assert_array_equal(a["raw"], b["raw"])  # the simulation does not depend on rendering
    for view in DEFAULT_VIEWS:
        np.testing.assert_array_equal(rendered_after_skips["views"][view], full[-1]["views"][view])


def test_action_repeat_holds_each_action_for_k_simulator_steps():
    actions = [np.array([0.5, -0.2, 0.1, 1.0], np.float32), np.array([-0.3, 0.4, 0.0, -1.0], np.float32)]
    with MetaWorldEnv("reach-v3", MetaWorldConfig(image_size=(16, 16), action_repeat=2, max_episode_steps=2)) as env:
        assert env.fps == 40
        env.reset(seed=5)
        held = [env.step(a) for a in actions]
        assert held[-1][3]  # truncated after 2 policy steps (4 simulator steps)
    with MetaWorldEnv("reach-v3", MetaWorldConfig(image_size=(16, 16))) as env:
        assert env.fps == 80
        env.reset(seed=5)
        single = [env.step(a) for a in actions for _ in range(2)]
    for k, step in enumerate(held):
        np.testing.assert_array_equal(step[0]["raw"], single[2 * k + 1][0]["raw"])
        np.testing.assert_array_equal(step[0]["views"]["scene"], single[2 * k + 1][0]["views"]["scene"])
        assert step[1] == pytest.approx(single[2 * k][1] + single[2 * k + 1][1])  # the held steps' rewards summed
    with pytest.raises(ValueError, match="action_repeat must be a positive int"):
        MetaWorldConfig(action_repeat=0)


def test_every_metaworld_task_has_an_instruction_and_an_expert():
    from enfold.envs.metaworld import ALL_TASKS, EXPERTS

    assert len(ALL_TASKS) == 50 and list(ALL_TASKS)[:10] == list(MT10_TASKS) and set(EXPERTS) == set(ALL_TASKS)
    assert ALL_TASKS["peg-unplug-side-v3"] == "peg unplug side"
    episode = rollout_expert("reach-wall-v3", seed=0, config=MetaWorldConfig(image_size=(16, 16)))
    assert episode.success and episode.instruction == "reach wall"
    with pytest.raises(ValueError, match="unknown MetaWorld task 'nope-v3'"):
        MetaWorldEnv("nope-v3")


@pytest.mark.parametrize("task", ["drawer-open-v3", "window-close-v3"])
def test_reset_observes_the_scene_as_placed(task):
    # MetaWorld's own reset observation of these tasks predates its last placement (hand off by up to 0.2 m)
    with MetaWorldEnv(task, MetaWorldConfig(views=("scene",), image_size=(32, 32))) as env:
        first = env.reset(seed=2)["raw"]
        np.testing.assert_allclose(first[:3], env._env.get_endeff_pos(), atol=1e-9)
        np.testing.assert_allclose(first[4:7], env._env._get_pos_objects()[:3], atol=1e-9)
        np.testing.assert_array_equal(first[18:36], first[:18])  # at reset the previous frame is this one
        held = env.step(np.zeros(4), render=False)[0]["raw"]
        assert np.abs(held[:7] - first[:7]).max() < 0.01  # a zero action leaves hand and object where they were
