"""`EnfoldPolicy`: `select_action` over an Enfold control export, with LeRobot's batch keys and an action queue.

Each prediction runs `enfold.policy.ControlPolicy.infer` (the encoder and the action head, the export's own state
normalization, actions unnormalized and clamped): LeRobot's images (float in [0, 1] or uint8, channels first) become
the uint8 camera images ControlPolicy fits to its views as training did, the state is taken in the dataset's units,
and the task strings are the instructions. The first `n_action_steps` actions of each chunk are queued.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy

from .configuration_enfold import EnfoldConfig


class EnfoldPolicy(PreTrainedPolicy):
    config_class = EnfoldConfig
    name = "enfold"

    def __init__(self, config: EnfoldConfig, **kwargs: Any) -> None:
        super().__init__(config)
        from enfold.policy import ControlPolicy

        config.validate_features()
        self.control = ControlPolicy.load(
            config.control_dir, device=config.device or "cpu", clamp_actions=config.clamp_actions, seed=config.seed
        )
        self.n_action_steps = config.n_action_steps or self.control.config.temporal.replan_steps
        if self.n_action_steps > self.control.horizon:
            raise ValueError(f"n_action_steps {self.n_action_steps} exceeds the chunk length {self.control.horizon}")
        views = list(self.control.view_shapes)
        self.image_keys = dict(config.image_keys) or {f"observation.images.{v}": v for v in views}
        if sorted(self.image_keys.values()) != sorted(views):
            raise ValueError(f"policy.image_keys {self.image_keys} must name each view of the export {views} once")
        self._action_queue: deque[torch.Tensor] = deque(maxlen=self.n_action_steps)

    def get_optim_params(self) -> list:
        return []  # nothing trains here

    def reset(self) -> None:
        self._action_queue.clear()
        self.control.reseed(self.config.seed)

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict | None]:
        raise NotImplementedError("EnfoldPolicy runs inference only; train with `enfold train`")

    def _enfold_observation(self, batch: dict[str, Any]) -> dict[str, Any]:
        views = {}
        for key, view in self.image_keys.items():
            if key not in batch:
                raise KeyError(f"the batch lacks {key!r} (view {view!r}); it has {sorted(batch)}")
            image = torch.as_tensor(batch[key])
            if image.ndim == 3:
                image = image.unsqueeze(0)
            if image.is_floating_point():
                image = (image.float() * 255.0).round().clamp(0, 255).to(torch.uint8)
            views[view] = np.ascontiguousarray(image.permute(0, 2, 3, 1).cpu().numpy())  # (B, H, W, 3)
        state = torch.as_tensor(batch[self.config.state_key]).float()
        state = state.unsqueeze(0) if state.ndim == 1 else state
        task = batch.get(self.config.task_key)
        if isinstance(task, str):
            task = [task] * state.shape[0]
        return {"views": views, "state": state.cpu().numpy(), "instruction": list(task) if task is not None else None}

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Any], **kwargs: Any) -> torch.Tensor:
        """(B, horizon, action_dim) in the dataset's action units."""
        chunk = self.control.infer(self._enfold_observation(batch))
        return torch.from_numpy(np.ascontiguousarray(chunk, dtype=np.float32))

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any], **kwargs: Any) -> torch.Tensor:
        """(B, action_dim): the next queued action; a new chunk is predicted when the queue is empty."""
        if not self._action_queue:
            chunk = self.predict_action_chunk(batch)[:, : self.n_action_steps]
            self._action_queue.extend(chunk.transpose(0, 1))
        return self._action_queue.popleft()
