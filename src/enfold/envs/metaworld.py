"""MetaWorld MT10 as an image-and-proprioception environment, with MetaWorld's scripted experts for demonstrations.

Observations are what the policies consume: camera views rendered off-screen (``scene``: a fixed camera that sees the
robot and the whole table; ``gripper``: the wrist camera) and a 4-D proprioceptive state (hand xyz, gripper opening).
The full 39-D MetaWorld observation is kept under ``raw`` because the scripted experts read object and goal positions.

Rendering dominates the cost of a step on CPU, so each environment owns one renderer, created once, with MuJoCo's
shadows, reflections and multi-sampling switched off (about ten times faster with Mesa's software rasteriser).
"""

from __future__ import annotations

from enfold.envs.rendering import HeadlessGLError, configure_headless_gl

# MUJOCO_GL must be in the environment before mujoco (imported by metaworld) is, so this runs before those imports.
# A failure is kept rather than raised: the task tables below stay importable without OpenGL, and the error (naming the
# missing libraries and scripts/install_system_deps.sh) is raised when an environment is built.
try:
    GL_BACKEND: str | None = configure_headless_gl()
    _GL_ERROR: HeadlessGLError | None = None
except HeadlessGLError as error:
    GL_BACKEND, _GL_ERROR = None, error

import atexit
import dataclasses
import functools
import math
import types
import warnings
import weakref
from collections.abc import Callable, Mapping
from typing import Any, TypedDict

import mujoco
import numpy as np
from gymnasium.spaces import Box
from metaworld.env_dict import ALL_V3_ENVIRONMENTS, MT10_V3
from metaworld.policies import ENV_POLICY_MAP
from metaworld.policies.policy import Policy
from metaworld.sawyer_xyz_env import SawyerXYZEnv

__all__ = [
    "ALL_TASKS",
    "DEFAULT_SCENE_FOVY",
    "DEFAULT_VIEWS",
    "EXPERTS",
    "GL_BACKEND",
    "MOVABLE_OBJECT_TASKS",
    "MT10_EXPERTS",
    "MT10_TASKS",
    "POST_SUCCESS_STEPS",
    "RAW_OBS_DIM",
    "STATE_DIM",
    "UPSIDE_DOWN_CAMERAS",
    "VIEW_NAMES",
    "Episode",
    "MetaWorldConfig",
    "MetaWorldEnv",
    "Observation",
    "expert_action",
    "rollout_expert",
]

# The MT10 tasks in MetaWorld's own order, each with the instruction given to the policy. Colours name the goal
# markers as rendered (reach: red, push: green, pick-place: blue): in the images they are the only cue to the goal.
MT10_TASKS: Mapping[str, str] = types.MappingProxyType(
    {
        "reach-v3": "reach the red goal position",
        "push-v3": "push the puck to the green goal",
        "pick-place-v3": "pick up the puck and place it at the blue goal",
        "door-open-v3": "open the door",
        "drawer-open-v3": "open the drawer",
        "drawer-close-v3": "close the drawer",
        "button-press-topdown-v3": "press the button from the top",
        "peg-insert-side-v3": "insert the peg into the hole from the side",
        "window-open-v3": "slide the window open",
        "window-close-v3": "slide the window closed",
    }
)
assert tuple(MT10_TASKS) == tuple(MT10_V3), "MT10_TASKS must list MetaWorld's MT10 tasks in its order"

# Every MetaWorld v3 task, MT10's first (in its order), then the other forty by name: what `enfold collect` can
# record (the others feed action-free video pools). Their instructions are their names in words.
ALL_TASKS: Mapping[str, str] = types.MappingProxyType(
    {
        **MT10_TASKS,
        **{
            task: task.removesuffix("-v3").replace("-", " ")
            for task in sorted(ALL_V3_ENVIRONMENTS)
            if task not in MT10_TASKS
        },
    }
)

# MetaWorld's scripted expert for each task (on MT10 they succeed on about 98% of seeds).
EXPERTS: Mapping[str, type[Policy]] = types.MappingProxyType({task: ENV_POLICY_MAP[task] for task in ALL_TASKS})
MT10_EXPERTS: Mapping[str, type[Policy]] = types.MappingProxyType({task: EXPERTS[task] for task in MT10_TASKS})

VIEW_NAMES = ("scene", "gripper", "side")
DEFAULT_VIEWS = ("scene", "gripper")
STATE_DIM = 4  # hand xyz (raw[0:3]) and gripper opening in [0, 1] (raw[3]), MetaWorld's proprioceptive part
RAW_OBS_DIM = 39  # (hand, gripper, objects) now and one step before (18 + 18), then the goal position (3)
ACTION_DIM = 4  # hand xyz displacement and gripper effort, each in [-1, 1]

# The scene camera's vertical field of view (degrees; MetaWorld declares 60): at 64x64, 40 makes the 1-3 pixel goal
# markers, puck and peg about 1.5 times larger and keeps the doors, drawers and windows in view.
DEFAULT_SCENE_FOVY = 40.0

# Tasks whose object is a free body at qpos[9:12] (MetaWorld's `_set_obj_xyz` sets it), which `move_object` displaces.
MOVABLE_OBJECT_TASKS = frozenset({"push-v3", "pick-place-v3"})

# Steps recorded after the first success, so that a demonstration's last frames show the goal achieved and held.
POST_SUCCESS_STEPS = 10

# Demonstrations with action noise (DART): the noise added to the executed hand motion is redrawn every this many steps,
# so that it moves the hand off the expert's path by more than one step's jitter before the expert corrects it.
NOISE_HOLD_STEPS = 4

# MetaWorld's corner cameras are declared with their image "up" axis pointing below the horizon, so they render upside
# down. Rotating by 180 degrees (flipping both axes) gives the upright, unmirrored picture; a vertical flip alone would
# mirror the scene left-right.
UPSIDE_DOWN_CAMERAS = frozenset({"corner", "corner2", "corner3", "corner4"})


@dataclasses.dataclass(frozen=True)
class MetaWorldConfig:
    """What an environment renders and how long an episode may last.

    ``scene_camera`` "corner4" sees the robot and the whole table from the front-right (the viewpoint LeRobot's
    MetaWorld uses); "gripperPOV" is the wrist camera looking down between the fingers. Experts need 36-250 steps
    (median 45-92 per task), hence 300 steps by default.

    At 64x64 the goal markers, the puck and the peg are 1-3 pixels: ``scene_fovy`` narrows the scene camera's
    vertical field of view from MetaWorld's 60 degrees (None keeps it) so they cover more pixels while the workspace
    stays in view, ``scene_lookat`` turns the scene camera (from where it stands) to face a point of the world
    (metres; MetaWorld's objects and goals lie around (0, 0.7, 0.1), while corner4 faces (-0.33, 0.74, 0), left of
    them, so that at a narrow field of view the goals leave the frame), and ``render_scale`` renders k times larger
    and averages k x k blocks (anti-aliasing: a small object blends into its pixel instead of appearing or vanishing
    as it moves across the sampling grid).
    """

    views: tuple[str, ...] = DEFAULT_VIEWS
    image_size: tuple[int, int] = (64, 64)  # (height, width)
    max_episode_steps: int = 300
    scene_camera: str = "corner4"
    gripper_camera: str = "gripperPOV"
    scene_fovy: float | None = DEFAULT_SCENE_FOVY
    scene_lookat: tuple[float, float, float] | None = None  # None: MetaWorld's orientation of the scene camera
    # A second fixed camera from the other side (not rendered unless "side" is in views): one view cannot tell how far
    # along its line of sight a point in the air lies (reach's and pick-place's goals), two views from apart can.
    side_camera: str = "corner"
    side_fovy: float | None = None
    side_lookat: tuple[float, float, float] | None = None
    render_scale: int = 1
    # Each action held for k simulator steps (DrQ-v2's MetaWorld setting is 2): the control rate is 80 / k Hz, and
    # max_episode_steps, horizons and strides count the policy's steps, not the simulator's.
    action_repeat: int = 1

    def __post_init__(self) -> None:
        unknown = [view for view in self.views if view not in VIEW_NAMES]
        if not self.views or unknown or len(set(self.views)) != len(self.views):
            raise ValueError(f"views must be distinct names among {VIEW_NAMES}, got {self.views}")
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"image_size must be (height, width) of positive ints, got {self.image_size}")
        if self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be positive, got {self.max_episode_steps}")
        for view, fovy, lookat in (
            ("scene", self.scene_fovy, self.scene_lookat),
            ("side", self.side_fovy, self.side_lookat),
        ):
            if fovy is not None and not 1.0 <= fovy <= 170.0:
                raise ValueError(f"{view}_fovy must be in [1, 170] degrees (or None), got {fovy}")
            if lookat is not None and (len(lookat) != 3 or not all(math.isfinite(float(v)) for v in lookat)):
                raise ValueError(f"{view}_lookat must be a world point (x, y, z) in metres or None, got {lookat}")
        if not isinstance(self.render_scale, int) or self.render_scale < 1:
            raise ValueError(f"render_scale must be a positive int, got {self.render_scale}")
        if not isinstance(self.action_repeat, int) or self.action_repeat < 1:
            raise ValueError(f"action_repeat must be a positive int, got {self.action_repeat}")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MetaWorldConfig:
        """The config as `dataclasses.asdict` wrote it (JSON lists back to tuples), unknown keys refused."""
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - fields)
        if unknown:
            raise ValueError(f"unknown MetaWorldConfig keys {unknown}; known: {sorted(fields)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})

    def camera(self, view: str) -> str:
        """The MuJoCo camera that renders ``view``."""
        return {"scene": self.scene_camera, "gripper": self.gripper_camera, "side": self.side_camera}[view]

    def aim(self, view: str) -> tuple[float | None, tuple[float, float, float] | None]:
        """(field of view, look-at point) set for ``view``'s camera; None keeps MetaWorld's."""
        return {"scene": (self.scene_fovy, self.scene_lookat), "side": (self.side_fovy, self.side_lookat)}.get(
            view, (None, None)
        )


class Observation(TypedDict):
    views: dict[str, np.ndarray]  # view name -> uint8 (H, W, 3)
    state: np.ndarray  # float32 (STATE_DIM,)
    raw: np.ndarray  # float64 (RAW_OBS_DIM,), MetaWorld's full observation, for the experts


@dataclasses.dataclass
class Episode:
    """One demonstration: per-step arrays of length T, where ``views``/``state`` are observed before ``action``."""

    task: str
    instruction: str
    seed: int
    views: dict[str, np.ndarray]  # view name -> uint8 (T, H, W, 3)
    state: np.ndarray  # float32 (T, STATE_DIM)
    action: np.ndarray  # float32 (T, ACTION_DIM), in [-1, 1]: the expert's action (with action noise: not the executed)
    reward: np.ndarray  # float32 (T,), MetaWorld's reward for each action
    step_success: np.ndarray  # bool (T,), MetaWorld's success flag after each action
    success: bool  # the task was achieved at some step
    first_success: int | None  # index of the first step whose action achieved the task

    def __len__(self) -> int:
        return len(self.action)


def aim_camera(model: mujoco.MjModel, camera_id: int, target: tuple[float, float, float]) -> None:
    """Turn a camera fixed in the world to face ``target`` from where it stands, world up as the picture's up."""
    name = model.camera(camera_id).name
    if model.cam_bodyid[camera_id] != 0 or model.cam_mode[camera_id] != mujoco.mjtCamLight.mjCAMLIGHT_FIXED:
        raise ValueError(f"camera {name!r} moves with a body: only world cameras can be aimed")
    forward = np.asarray(target, dtype=np.float64) - model.cam_pos[camera_id]
    right = np.cross(forward, (0.0, 0.0, 1.0))
    if np.linalg.norm(right) < 1e-6:
        raise ValueError(f"cannot aim camera {name!r} at {target}: the point is on it or straight above or below it")
    forward /= np.linalg.norm(forward)
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    axes = np.stack([right, up, -forward], axis=1)  # MuJoCo cameras look down their -z axis, y up, x right
    mujoco.mju_mat2Quat(model.cam_quat[camera_id], axes.flatten())


class MetaWorldEnv:
    """One MetaWorld task (MT10's, or any of `ALL_TASKS`), gymnasium-style: ``reset(seed)``, then ``step(action)``
    until ``truncated``.

    The seed alone determines the initial state (object and goal positions); ``terminated`` is always False as
    MetaWorld tasks have no terminal state, and ``info["success"]`` says whether the task is achieved.
    """

    def __init__(self, task: str, config: MetaWorldConfig | None = None) -> None:
        if _GL_ERROR is not None:
            raise _GL_ERROR
        if task not in ALL_TASKS:
            raise ValueError(
                f"unknown MetaWorld task {task!r}; MT10's are {list(MT10_TASKS)} "
                "(all 50: enfold.envs.metaworld.ALL_TASKS)"
            )
        self.task = task
        self.instruction = ALL_TASKS[task]
        self.config = config or MetaWorldConfig()
        self._env = _make_seedable_env(task, self.config.max_episode_steps * self.config.action_repeat)
        self.action_space: Box = self._env.action_space
        self._cameras = {view: self.config.camera(view) for view in self.config.views}
        self._camera_ids = {view: _camera_id(self._env.model, camera) for view, camera in self._cameras.items()}
        self._turned = {view: camera in UPSIDE_DOWN_CAMERAS for view, camera in self._cameras.items()}
        for view, camera_id in self._camera_ids.items():
            fovy, lookat = self.config.aim(view)
            if fovy is not None:
                self._env.model.cam_fovy[camera_id] = fovy
            if lookat is not None:
                aim_camera(self._env.model, camera_id, lookat)
                self._turned[view] = False  # aimed with world up as the image's up: upright as rendered
        height, width = self.config.image_size
        scale = self.config.render_scale
        self._renderer = _make_renderer(self._env.model, height * scale, width * scale)
        # mujoco terminates its EGL display at exit, and a renderer freed after that prints an EGLError; atexit runs the
        # last registered first, and mujoco registered with the first renderer, so this closes ours in time.
        self._close_at_exit = functools.partial(_close_renderer, weakref.ref(self._renderer))
        atexit.register(self._close_at_exit)
        self._steps: int | None = None  # None until the first reset, so stepping too early is caught

    @property
    def fps(self) -> int:
        """Control rate: one action per simulator frame_skip (MetaWorld: 80 Hz), over the action repeat."""
        return round(1.0 / (self._env.dt * self.config.action_repeat))

    @property
    def model(self) -> mujoco.MjModel:
        return self._env.model

    @property
    def data(self) -> mujoco.MjData:
        return self._env.data

    def reset(self, seed: int) -> Observation:
        """Start an episode whose initial state is a function of ``seed`` only."""
        if seed < 0:
            raise ValueError(f"seed must be non-negative, got {seed}")
        # MetaWorld draws the object/goal vector from env.np_random at reset when seeded_rand_vec is set; reseeding it
        # here makes every reset independent of earlier episodes (mj_resetData clears the rest of the simulation).
        self._env.seed(seed)
        self._env.reset()
        # MetaWorld's reset draws the goal twice and moves the goal site after its last forward pass, so until the first
        # step the marker would be drawn at the discarded goal, not the observed one; recompute positions first.
        mujoco.mj_forward(self._env.model, self._env.data)
        # and read the observation after it: the one reset returns predates the placement for some tasks (drawer-open,
        # window-open, window-close: hand and object off by up to 0.2 m); at reset the previous frame is this one
        raw = self._env._get_obs()
        raw[18:36] = raw[:18]
        self._steps = 0
        return self._observation(raw)

    def step(self, action: np.ndarray, render: bool = True) -> tuple[Observation, float, bool, bool, dict[str, Any]]:
        """Apply a 4-D action in [-1, 1] (MetaWorld clips beyond it): (obs, reward, terminated, truncated, info).

        ``render=False`` skips the cameras (``obs["views"]`` is empty): rendering is most of a step's cost, and a
        policy that replans every K steps looks at one observation in K."""
        if self._steps is None or self._steps >= self.config.max_episode_steps:
            raise RuntimeError("call reset() before step() (first use, or the episode was truncated)")
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (ACTION_DIM,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be {ACTION_DIM} finite values, got {action}")
        reward, success = 0.0, False
        for _ in range(self.config.action_repeat):  # the action held; success at any of its simulator steps counts
            raw, step_reward, terminated, _, info = self._env.step(action)
            reward, success = reward + float(step_reward), success or bool(info["success"])
        self._steps += 1
        info = {**info, "success": success}
        truncated = self._steps >= self.config.max_episode_steps
        return self._observation(raw, render), float(reward), bool(terminated), truncated, info

    def move_object(self, offset: np.ndarray, render: bool = True) -> Observation:
        """Displace the task's object by ``offset`` (x, y[, z], metres) in the simulator, mid-episode, and return the
        observation of the changed scene (the human intervention of the paper's re-imagining figure).

        Only tasks whose object is a free body (MOVABLE_OBJECT_TASKS) can be moved; the object's velocity is zeroed."""
        if self._steps is None:
            raise RuntimeError("call reset() before move_object()")
        if self.task not in MOVABLE_OBJECT_TASKS:
            raise ValueError(f"task {self.task!r} has no free object to move; movable: {sorted(MOVABLE_OBJECT_TASKS)}")
        offset = np.asarray(offset, dtype=np.float64)
        if offset.shape not in ((2,), (3,)) or not np.all(np.isfinite(offset)):
            raise ValueError(f"offset must be 2 or 3 finite values (metres), got {offset}")
        position = self.data.qpos[9:12].copy()
        position[: len(offset)] += offset
        self._env._set_obj_xyz(position)
        mujoco.mj_forward(self._env.model, self._env.data)
        return self._observation(self._env._get_obs(), render)

    def render(self) -> dict[str, np.ndarray]:
        """The configured views of the current state, upright, as uint8 (H, W, 3)."""
        views = {}
        for view, camera_id in self._camera_ids.items():
            self._renderer.update_scene(self._env.data, camera=camera_id)
            image = self._renderer.render()
            if self.config.render_scale > 1:
                image = _average_blocks(image, self.config.render_scale)
            views[view] = np.ascontiguousarray(image[::-1, ::-1]) if self._turned[view] else image
        return views

    def close(self) -> None:
        atexit.unregister(self._close_at_exit)
        self._renderer.close()
        self._env.close()

    def __enter__(self) -> MetaWorldEnv:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def _observation(self, raw: np.ndarray, render: bool = True) -> Observation:
        raw = np.array(raw, dtype=np.float64)
        views = self.render() if render else {}
        return Observation(views=views, state=raw[:STATE_DIM].astype(np.float32), raw=raw)


def _average_blocks(image: np.ndarray, k: int) -> np.ndarray:
    """(k*H, k*W, 3) uint8 -> (H, W, 3): the mean of each k x k block, rounded (a box-filter downsample)."""
    h, w = image.shape[0] // k, image.shape[1] // k
    blocks = image.reshape(h, k, w, k, 3).astype(np.float32)
    return (blocks.mean(axis=(1, 3)) + 0.5).astype(np.uint8)


def expert_action(task: str, raw_obs: np.ndarray) -> np.ndarray:
    """MetaWorld's scripted expert action for ``task`` given the 39-D observation, clipped to [-1, 1] as float32.

    Clipping changes nothing the environment does (it clips the motion and MuJoCo clamps the gripper control) but makes
    the recorded action the one actually applied.
    """
    raw_obs = np.asarray(raw_obs, dtype=np.float64)
    if raw_obs.shape != (RAW_OBS_DIM,):
        raise ValueError(f"the expert needs MetaWorld's {RAW_OBS_DIM}-D observation (obs['raw']), got {raw_obs.shape}")
    with warnings.catch_warnings():
        # The experts' proportional gains exceed 1 on purpose and warn about it on every call.
        warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
        action = _expert(task).get_action(raw_obs)
    return np.clip(action, -1.0, 1.0).astype(np.float32)


def check_action_noise(action_noise: float) -> None:
    """Refuse an action-noise standard deviation that is negative or not finite."""
    if not (action_noise >= 0.0 and math.isfinite(action_noise)):
        raise ValueError(f"action_noise must be a finite standard deviation >= 0, got {action_noise}")


def rollout_expert(
    task: str,
    seed: int,
    config: MetaWorldConfig | None = None,
    progress: Callable[[int], object] | None = None,
    *,
    env: MetaWorldEnv | None = None,
    action_noise: float = 0.0,
) -> Episode:
    """Record the scripted expert on ``task`` from the initial state of ``seed``.

    The episode ends POST_SUCCESS_STEPS steps after the first success, or at ``config.max_episode_steps``.
    ``action_noise`` > 0 executes the expert's hand motion plus Gaussian noise of that standard deviation (redrawn every
    NOISE_HOLD_STEPS steps, drawn from ``seed``) while recording the expert's own action as the label (DART, Laskey et
    al. 2017): the demonstrations then show how the expert corrects states a little off its path, which a policy
    reaches as soon as it errs.
    ``progress`` is called with 1 after every step (so ``tqdm.update`` fits). Pass ``env`` (built for the same task and
    config) to reuse its simulator and renderer across demonstrations; otherwise one is built and closed here.
    """
    check_action_noise(action_noise)
    if env is None:
        with MetaWorldEnv(task, config) as own_env:
            return _record(own_env, seed, progress, action_noise)
    if env.task != task or (config is not None and env.config != config):
        raise ValueError(f"env was built for {env.task!r} with {env.config}, not {task!r} with {config}")
    return _record(env, seed, progress, action_noise)


def _record(
    env: MetaWorldEnv, seed: int, progress: Callable[[int], object] | None, action_noise: float = 0.0
) -> Episode:
    obs = env.reset(seed)
    noise_rng = np.random.default_rng(seed)  # the noise is a function of the seed, like the initial state
    noise = np.zeros(ACTION_DIM, dtype=np.float32)
    frames: list[Observation] = []
    actions, rewards, successes = [], [], []
    first_success: int | None = None
    truncated = False
    while not truncated and (first_success is None or len(actions) < first_success + 1 + POST_SUCCESS_STEPS):
        action = expert_action(env.task, obs["raw"])
        if action_noise > 0.0 and len(actions) % NOISE_HOLD_STEPS == 0:
            noise[:3] = noise_rng.normal(0.0, action_noise, 3)  # the hand only; the gripper as the expert has it
        frames.append(obs)
        executed = np.clip(action + noise, -1.0, 1.0) if action_noise > 0.0 else action
        obs, reward, _, truncated, info = env.step(executed)
        if info["success"] and first_success is None:
            first_success = len(actions)
        actions.append(action)
        rewards.append(reward)
        successes.append(info["success"])
        if progress is not None:
            progress(1)
    return Episode(
        task=env.task,
        instruction=env.instruction,
        seed=seed,
        views={view: np.stack([frame["views"][view] for frame in frames]) for view in env.config.views},
        state=np.stack([frame["state"] for frame in frames]),
        action=np.stack(actions),
        reward=np.asarray(rewards, dtype=np.float32),
        step_success=np.asarray(successes, dtype=bool),
        success=first_success is not None,
        first_success=first_success,
    )


@functools.cache
def _expert(task: str) -> Policy:
    # The experts are stateless, so one instance per task serves every call.
    if task not in EXPERTS:
        raise ValueError(f"no expert for {task!r}; choose one of {list(EXPERTS)}")
    return EXPERTS[task]()


def _make_seedable_env(task: str, max_episode_steps: int) -> SawyerXYZEnv:
    """The task's MetaWorld env, fully observable, drawing a fresh object/goal vector from its seeded RNG at each reset.

    This is what MetaWorld's own ``*-goal-observable`` constructors set up, except that they freeze the vector after
    one reset; drawing it from ``env.np_random`` (``seeded_rand_vec``) makes ``env.seed(s)`` fix the initial state
    without touching numpy's global RNG as MetaWorld's benchmark task lists do.
    """
    env = ALL_V3_ENVIRONMENTS[task]()
    env._partially_observable = False  # the goal position is part of the observation: the experts need it
    del env.sawyer_observation_space  # a cached property that depends on the observability just changed
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    env._set_task_called = True  # no Task object: the randomisation above replaces MetaWorld's fixed task list
    # MetaWorld refuses to step past its horizon (500 by default); ours is the one that counts.
    env.max_path_length = max_episode_steps
    return env


def _camera_id(model: mujoco.MjModel, camera: str) -> int:
    camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if camera_id < 0:
        names = [model.camera(i).name for i in range(model.ncam)]
        raise ValueError(f"no camera {camera!r} in the MetaWorld model; it has {names}")
    return camera_id


def _close_renderer(renderer: weakref.ref[mujoco.Renderer]) -> None:
    if (alive := renderer()) is not None:
        alive.close()


def _make_renderer(model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    """An off-screen renderer without the effects that cost most on a software rasteriser."""
    # Multi-sampling is fixed when the GL context's buffers are created, so it must be off before the renderer exists.
    model.vis.quality.offsamples = 0
    # The off-screen buffer bounds the image size (MetaWorld declares 640x480); grow it for larger images.
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    renderer = mujoco.Renderer(model, height=height, width=width)
    # Scene flags persist across update_scene calls; shadows alone cost ~8x, floor reflections another ~1.6x.
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
    return renderer
