"""The LeRobot config of an Enfold control export: where it is and how LeRobot's batch keys reach its views."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig


@PreTrainedConfig.register_subclass("enfold")
@dataclass
class EnfoldConfig(PreTrainedConfig):
    """`control_dir`: an Enfold control export (config.json, model.safetensors, norm_stats.json). Inference only:
    Enfold trains with `enfold train` (its generator and losses are not a LeRobot policy's single forward)."""

    control_dir: str | None = None
    # actions executed from each predicted chunk before the next prediction (None: the export's replan_steps)
    n_action_steps: int | None = None
    seed: int = 0  # the action head's noise stream; `reset` restarts it
    clamp_actions: bool = True  # clamp to the training data's action bounds, as `enfold serve` does
    # LeRobot batch key -> Enfold view name; empty: "observation.images.<view>" for every view of the export
    image_keys: dict[str, str] = field(default_factory=dict)
    state_key: str = "observation.state"
    task_key: str = "task"
    # LeRobot's normalizer steps read this; none of them run here (the export normalizes with its own stats)
    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=dict)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.n_action_steps is not None and self.n_action_steps < 1:
            raise ValueError(f"n_action_steps must be >= 1, got {self.n_action_steps}")

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(lr=1e-4)

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        if not self.control_dir:
            raise ValueError("policy.control_dir: the Enfold control export to run (RUN_DIR/control)")
