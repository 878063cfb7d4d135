"""`ControlPolicy`: the control path as evaluation and serving use it.

It loads only a control-only export (RUN_DIR/control: config.json, encoder + action head weights, norm_stats.json;
never the generator or the VAE), normalizes the proprioceptive state as training did, predicts an action chunk with
the encoder and the action head, and maps the chunk back to the robot's action space, clamped to the dataset's action
bounds (`enfold.processor.Processor`: the same preprocessing as training). Observations are plain numpy:
``{"views": {name: uint8 (H, W, 3)}, "state": (S,), "instruction": str}``, or a batch of them with a leading
dimension; camera images of another size are fitted to the view's by the config's `data.image_fit`.

An export whose action head reads a state history (`temporal.state_history` K > 1) gets the state of this call and
those of the K - 1 calls before it, which the policy keeps (`StateHistory`; a caller that replans every
`replan_steps` frames, as training assumed, gives exactly the training windows' history). Call `reset()` when an
episode starts; the first call after it repeats its state into the past, as training windows do at an episode's start.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .data.stats import Normalizer
from .history import StateHistory
from .models.config import check_noise_scale, check_sampling_steps
from .models.enfold import CONFIG_NAME, CONTROL, WEIGHTS_NAME, Enfold
from .models.text_encoder import MemoTextEncoder
from .processor import Processor

NORM_STATS_NAME = "norm_stats.json"
ENV_CONFIG_NAME = "env_config.json"  # optional: how a simulator rendered the training images (see read_env_config)


def read_env_config(directory: str | Path) -> dict[str, Any] | None:
    """The export's record of the simulator settings its training data was collected with: {"benchmark": name,
    "config": fields of that benchmark's env config}, or None for data from elsewhere (a real robot, LIBERO files)."""
    path = Path(directory) / ENV_CONFIG_NAME
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from err
    if not isinstance(record, dict) or not isinstance(record.get("config"), dict) or "benchmark" not in record:
        raise ValueError(f"{path}: expected an object with 'benchmark' and 'config', got {record!r}")
    return record


@dataclass(frozen=True)
class ChunkTiming:
    """Milliseconds of one `infer` call: the model alone (encoder + action head) and the whole call."""

    model_ms: float
    total_ms: float


class ControlPolicy:
    """Encoder + action head + normalization of one control export; `infer` returns unnormalized action chunks."""

    def __init__(
        self,
        model: Enfold,
        normalizer: Normalizer,
        source: str = "",
        clamp_actions: bool = True,
        seed: int = 0,
        noise_scale: float | None = None,
        sampling_steps: int | None = None,
    ) -> None:
        config = model.config
        for key in (config.data.state_key, config.data.action_key):
            if key not in normalizer.stats:
                raise ValueError(f"normalization stats of {source or 'the policy'} lack {key!r}")
        self.processor = Processor(config, normalizer, clamp_actions)
        self.model = model.eval()
        if not isinstance(model.text_encoder, MemoTextEncoder):
            model.text_encoder = MemoTextEncoder(model.text_encoder)  # one text-encoder pass per instruction
        self.config = config
        self.normalizer = normalizer
        self.source = source
        self.generator = torch.Generator().manual_seed(seed)
        # None: the export's own (action_head.noise_scale); a value here overrides it for this policy
        self.noise_scale = config.action_head.noise_scale if noise_scale is None else check_noise_scale(noise_scale)
        # the Euler steps of the action flow per chunk (None: the export's action_head.sampling_steps)
        self.sampling_steps = config.action_head.sampling_steps if sampling_steps is None else sampling_steps
        check_sampling_steps(self.sampling_steps)
        self.action_bounds = self.processor.action_bounds
        self.history = StateHistory(config.temporal.state_history)  # this policy's own session (see `infer`)
        self.last_timing: ChunkTiming | None = None

    @classmethod
    def load(
        cls,
        directory: str | Path,
        device: str | torch.device = "cpu",
        clamp_actions: bool = True,
        seed: int = 0,
        noise_scale: float | None = None,
        sampling_steps: int | None = None,
    ) -> ControlPolicy:
        """Load RUN_DIR/control (or any directory holding the same three files), naming what is missing."""
        directory = Path(directory)
        if not directory.is_dir():
            raise FileNotFoundError(f"{directory}: no such checkpoint directory")
        missing = [n for n in (CONFIG_NAME, WEIGHTS_NAME, NORM_STATS_NAME) if not (directory / n).is_file()]
        if missing:
            hint = " (normalization stats travel with every export: re-export it with enfold train)" * (
                NORM_STATS_NAME in missing
            )
            raise FileNotFoundError(f"{directory} lacks {', '.join(missing)}{hint}")
        model = Enfold.from_pretrained(directory, components=CONTROL, device=device)
        normalizer = Normalizer.load(directory / NORM_STATS_NAME)
        return cls(model, normalizer, str(directory), clamp_actions, seed, noise_scale, sampling_steps)

    @property
    def clamp_actions(self) -> bool:
        return self.processor.clamp_actions

    @clamp_actions.setter
    def clamp_actions(self, value: bool) -> None:
        self.processor.clamp_actions = value

    @property
    def view_shapes(self) -> dict[str, tuple[int, int]]:
        """View name -> (height, width) the model takes (images of other sizes are fitted: `data.image_fit`)."""
        return self.processor.view_shapes

    @property
    def state_dim(self) -> int:
        return self.config.action_head.state_dim

    @property
    def action_dim(self) -> int:
        return self.config.action_head.action_dim

    @property
    def horizon(self) -> int:
        return self.config.temporal.action_horizon

    @property
    def state_history(self) -> int:
        """How many states the action head reads: this call's and those of the calls before it."""
        return self.config.temporal.state_history

    def reseed(self, seed: int) -> None:
        """Restart the action head's noise stream (evaluation reseeds per episode, for reproducible rollouts)."""
        self.generator.manual_seed(seed)

    def reset(self) -> None:
        """An episode starts: forget the states of the last one (a no-op for an action head without a history)."""
        self.history.reset()

    def infer(self, observation: Mapping[str, Any], history: StateHistory | None = None) -> np.ndarray:
        """Action chunk(s) in the dataset's action units: (horizon, A), or (B, horizon, A) for a batch. `history`:
        the session's own states (a server keeps one per connection); None: this policy's (`reset()` clears it)."""
        started = time.perf_counter()
        views, state, instruction, batched = self._parse(observation)
        device = self.model.device
        model_started = time.perf_counter()
        views_t = {k: torch.from_numpy(v).to(device) for k, v in views.items()}
        session = self.history if history is None else history
        state_t = torch.from_numpy(session.extend(self.processor.normalize_state(state)))
        noise = self.model.action_head.initial_noise(state_t.shape[0], self.generator, self.noise_scale)
        observation_t = {"views": views_t, "state": state_t}
        chunk = self.model.act(observation_t, instruction, self.sampling_steps, noise, self.generator)
        chunk = chunk.float().cpu().numpy()
        model_ms = (time.perf_counter() - model_started) * 1e3
        actions = self.processor.actions(chunk)
        self.last_timing = ChunkTiming(model_ms, (time.perf_counter() - started) * 1e3)
        return actions if batched else actions[0]

    def _parse(self, observation: Mapping[str, Any]) -> tuple[dict[str, np.ndarray], np.ndarray, Any, bool]:
        if not isinstance(observation, Mapping):
            raise TypeError(f"observation must be a mapping, got {type(observation).__name__}")
        for key in ("views", "state"):
            if key not in observation:
                raise KeyError(f"observation lacks {key!r} (has {sorted(map(str, observation))})")
        raw_views = observation["views"]
        if not isinstance(raw_views, Mapping):
            raise TypeError("observation['views'] must map view names to images")
        expected = self.view_shapes
        unknown, absent = set(raw_views) - set(expected), set(expected) - set(raw_views)
        if unknown or absent:
            raise KeyError(f"views {sorted(map(str, raw_views))} do not match the model's {sorted(expected)}")
        state = np.asarray(observation["state"])
        if state.dtype.kind not in "fiu":
            raise TypeError(f"observation['state'] must be numeric, got dtype {state.dtype}")
        batched = state.ndim == 2
        if state.ndim not in (1, 2) or state.shape[-1] != self.state_dim:
            raise ValueError(
                f"observation['state'] must have shape ({self.state_dim},) or (B, {self.state_dim}), got {state.shape}"
            )
        state = np.atleast_2d(state).astype(np.float32)
        if not np.all(np.isfinite(state)):
            raise ValueError("observation['state'] holds non-finite values")
        images = {}
        for name, (height, width) in expected.items():
            image = np.asarray(raw_views[name])
            if image.dtype != np.uint8:
                raise TypeError(f"view {name!r} must be uint8 (H, W, 3), got dtype {image.dtype}")
            ndim = 4 if batched else 3
            if image.ndim != ndim or image.shape[-1] != 3 or (batched and image.shape[0] != state.shape[0]):
                want = (state.shape[0], height, width, 3) if batched else (height, width, 3)
                raise ValueError(f"view {name!r} must have shape {want} (any height and width), got {image.shape}")
            images[name] = image
        views = self.processor.fit_views(images)  # to the model's view sizes by data.image_fit (a no-op at them)
        instruction = observation.get("instruction")
        if instruction is None:  # a one-task dataset's config names its task (None: the model asks for one)
            instruction = self.config.data.instruction
        if instruction is not None and not isinstance(instruction, (str, list, tuple)):
            raise TypeError(f"observation['instruction'] must be a string, got {type(instruction).__name__}")
        if isinstance(instruction, (list, tuple)):
            if len(instruction) != state.shape[0] or not all(isinstance(s, str) for s in instruction):
                raise ValueError("a batch of instructions must hold one string per state row")
            instruction = list(instruction)
        return views, state, instruction, batched
