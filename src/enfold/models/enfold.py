"""The Enfold model: predictive encoder U, prediction head F, video generator G (+ frozen VAE), action head D.

`compute_losses` is one training step's forward: one encoder pass, one teacher-forced generator pass, the three
losses, and every stop-gradient of Eq. (gradient_flow) in one place. `act` runs only U and D; `imagine` samples a
future with G and decodes it with the VAE.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file
from torch import nn

from ..processor import batched_image, canvas_tensor
from .action_head import ActionHead
from .config import EnfoldConfig
from .encoder import PredictiveEncoder
from .flow import FlowSchedule, add_noise, euler_sample, velocity_target
from .generator import GeneratorOutput, VideoGenerator
from .losses import action_loss, g2r_loss, g2r_target, r2g_loss
from .prediction_head import PredictionHead
from .text_encoder import CachedTextEncoder, HFTextEncoder, TextFeatures, build_text_encoder
from .vae import VideoVAE

CONTROL: tuple[str, ...] = ("encoder", "action_head")
FULL: tuple[str, ...] = ("encoder", "action_head", "prediction_head", "generator", "vae")
WEIGHTS_NAME = "model.safetensors"
CONFIG_NAME = "config.json"
# enfold-2: z is the final DINOv3 block's patch tokens at the encoder's width, read through each consumer's own
# projection (enfold-1 had a frozen, randomly initialised encoder.z_proj/z_norm in between).
FORMAT_VERSION = "enfold-2"


class CheckpointFormatError(ValueError):
    """An Enfold checkpoint written in another format version than this library reads."""


def check_checkpoint_format(weights: str | Path) -> None:
    """Refuse a model.safetensors of another Enfold format, before its config or tensors are read."""
    with safe_open(weights, framework="pt", device="cpu") as f:
        found = (f.metadata() or {}).get("format")
    if found != FORMAT_VERSION:
        why = {"enfold-1": " (z went through a frozen random projection that enfold-2 removed)"}.get(found, "")
        raise CheckpointFormatError(
            f"{weights} is an Enfold checkpoint of format {found!r}{why}; this version reads {FORMAT_VERSION!r}: "
            "train it again with this version (the weights cannot be converted: the action head and the generator "
            "read z at another width)"
        )


def _history_note(config: EnfoldConfig) -> str:
    """What a state of the wrong width should have been, where the action head reads a state history."""
    k = config.temporal.state_history
    return f" ({k} states of {config.action_head.state_dim} concatenated, oldest first)" if k > 1 else ""


@dataclass
class EnfoldBatch:
    """One batch of training windows. Images are float in [0, 1] (or uint8), channels first.

    views: name -> (B, 3, H, W), the current frame of each camera.
    video: name -> (B, 1 + F, 3, H, W), the current frame then the strided future (F = future frames / stride);
        or `video_latents` (B, C, latent frames, h, w) precomputed by the frozen VAE.
    """

    views: Mapping[str, torch.Tensor]
    state: torch.Tensor  # (B, state_dim x temporal.state_history): the state history, oldest first
    actions: torch.Tensor  # (B, horizon, action_dim)
    instruction: list[str] | None = None
    text: TextFeatures | None = None  # precomputed instruction features (skips the text encoder)
    action_is_pad: torch.Tensor | None = None  # (B, horizon) True past the episode end
    action_labelled: torch.Tensor | None = None  # (B,) False: a window of action-free video (no action loss)
    video: Mapping[str, torch.Tensor] | None = None
    video_latents: torch.Tensor | None = None
    task_views: Mapping[str, torch.Tensor] | None = None  # the task head's own (augmented) views; None: `views`


@dataclass
class Losses:
    total: torch.Tensor
    g2r: torch.Tensor
    r2g: torch.Tensor
    action: torch.Tensor

    def as_floats(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name).detach()) for f in dataclasses.fields(self)}


def _action_mask(batch: EnfoldBatch, device: torch.device) -> torch.Tensor | None:
    """(B, horizon) True where the action loss must not look: past the episode end, and all of an unlabelled window."""
    is_pad = batch.action_is_pad.to(device).bool() if batch.action_is_pad is not None else None
    if batch.action_labelled is None:
        return is_pad
    unlabelled = ~batch.action_labelled.to(device).bool()[:, None].expand(-1, batch.actions.shape[1])
    return unlabelled if is_pad is None else is_pad | unlabelled


def training_components(config: EnfoldConfig) -> tuple[str, ...]:
    """What a training step of this objective runs: the generator and VAE only where the variant uses them."""
    parts = ["encoder", "action_head"]
    if config.loss.variant != "action-only":
        parts.append("prediction_head")
    if config.uses_generator:
        parts += ["generator", "vae"]
    return tuple(c for c in FULL if c in parts)


def future_pixel_target(clip: torch.Tensor, config: EnfoldConfig) -> torch.Tensor:
    """The future-pixels ablation's target: the raw future frames under each generator token, in [-1, 1].

    clip: (B, 3, 1 + F, H, W); future frames are grouped as the causal VAE groups them (temporal compression),
    and each group is cut into the generator's spatial patches: (B, T' * h' * w', k * 3 * p * p).
    """
    k = config.vae.temporal_compression
    p = config.vae.spatial_compression * config.generator.patch_size[1]
    future = clip[:, :, 1:] * 2.0 - 1.0
    b, c, f, h, w = future.shape
    patches = future.reshape(b, c, f // k, k, h // p, p, w // p, p)
    return patches.permute(0, 2, 4, 6, 3, 1, 5, 7).reshape(b, (f // k) * (h // p) * (w // p), k * c * p * p)


class Enfold(nn.Module):
    def __init__(
        self,
        config: EnfoldConfig,
        components: Iterable[str] | None = None,
        text_encoder: HFTextEncoder | CachedTextEncoder | None = None,
    ) -> None:
        super().__init__()
        self.config = config
        components = training_components(config) if components is None else tuple(components)
        unknown = set(components) - set(FULL)
        if unknown or not set(CONTROL) <= set(components):
            raise ValueError(f"components must include {CONTROL} and be among {FULL}, got {tuple(components)}")
        has_prediction_head = config.loss.variant != "action-only"  # action-only: nothing reads the multi-level taps
        self.components = tuple(
            c for c in FULL if c in set(components) and (has_prediction_head or c != "prediction_head")
        )
        c = config
        self.encoder = PredictiveEncoder(c.encoder, c.text.pooled_dim, c.canvas_size, multi_level=has_prediction_head)
        self.action_head = ActionHead(
            c.action_head, c.encoder.hidden_size, c.temporal.action_horizon, c.encoder_grid, c.temporal.state_history
        )
        if "prediction_head" in self.components:
            self.prediction_head = PredictionHead(
                c.prediction_head, c.multi_level_dim, c.g2r_target_dim, c.encoder_grid, c.generator_grid
            )
        if "generator" in self.components:
            z_dim = None if c.loss.variant == "video-only" else c.encoder.hidden_size  # the video-only G sees no z
            self.generator = VideoGenerator(c.generator, c.vae.z_dim, c.text.token_dim, z_dim)
            self.generator_schedule = FlowSchedule(shift=c.generator.flow_shift)
        if "vae" in self.components:
            self.vae = VideoVAE(c.vae)
        if has_prediction_head:
            # Eq. (gradient_flow) reads z only detached and trains U through the multi-level tokens, so no loss
            # reaches DINOv3's final norm: it stays as loaded (pretrained) or as initialised (the identity affine of a
            # fresh LayerNorm, i.e. a plain normalisation), frozen so that DDP does not wait for its gradient.
            self.encoder.vit.norm.requires_grad_(False)
        self._text_encoder = text_encoder

    # --- inputs ---------------------------------------------------------------------------------------------------

    @property
    def text_encoder(self) -> HFTextEncoder | CachedTextEncoder:
        if self._text_encoder is None:
            self._text_encoder = build_text_encoder(self.config.text, self.device)
        return self._text_encoder

    @text_encoder.setter
    def text_encoder(self, encoder: HFTextEncoder | CachedTextEncoder) -> None:
        self._text_encoder = encoder

    @property
    def device(self) -> torch.device:
        return self.encoder.text_proj.weight.device

    def encode_text(self, instruction: str | list[str] | None, batch_size: int) -> TextFeatures:
        if instruction is None:
            raise ValueError("missing instruction: Enfold is conditioned on a task instruction for every sample")
        texts = [instruction] * batch_size if isinstance(instruction, str) else list(instruction)
        if len(texts) != batch_size:
            raise ValueError(f"got {len(texts)} instructions for a batch of {batch_size}")
        return self.text_encoder.encode(texts).to(self.device)

    def _check_views(self, views: Mapping[str, torch.Tensor], what: str = "views") -> None:
        expected = self.config.view_names
        if not isinstance(views, Mapping):
            raise TypeError(f"{what} must map view names {list(expected)} to images, got {type(views).__name__}")
        if set(views) != set(expected):
            raise ValueError(
                f"preset {self.config.name!r} takes {len(expected)} views {list(expected)}, got {len(views)}: "
                f"{sorted(views)}"
            )
        for layout in self.config.views:
            shape = tuple(views[layout.name].shape)
            if len(shape) < 3 or shape[-3:] != (3, layout.height, layout.width):
                raise ValueError(
                    f"{what}[{layout.name!r}] has shape {shape}; preset {self.config.name!r} expects "
                    f"(..., 3, {layout.height}, {layout.width})"
                )

    def _check_vector(self, tensor: torch.Tensor, dim: int, name: str, ndim: int) -> None:
        if tensor.ndim != ndim or tensor.shape[-1] != dim:
            raise ValueError(
                f"{name} has shape {tuple(tensor.shape)}; preset {self.config.name!r} expects "
                f"last dimension {dim} and {ndim} dimensions"
            )

    def canvas(self, views: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """The encoder's input from views at the config's sizes: tiled, float in [0, 1], on the model's device."""
        return canvas_tensor(views, self.config.views, self.device)

    # --- training -------------------------------------------------------------------------------------------------

    def forward(self, batch: EnfoldBatch, generator: torch.Generator | None = None, stage: str = "joint") -> Losses:
        """A training step's forward, so that DDP/FSDP wrappers see it: `compute_losses` (joint training), the
        teacher's warm-up (`warmup_losses`) or the action head over a still encoder (`head_losses`)."""
        if stage == "generator-warmup":
            return self.warmup_losses(batch, generator)
        if stage == "action-head":
            return self.head_losses(batch, generator)
        if stage != "joint":
            raise ValueError(f"stage must be 'joint', 'generator-warmup' or 'action-head', got {stage!r}")
        return self.compute_losses(batch, generator)

    def warmup_losses(self, batch: EnfoldBatch, generator: torch.Generator | None = None) -> Losses:
        """The teacher's pretraining, before joint training: R2G of the video-only generator, and nothing else runs.

        The paper's generator arrives pretrained (Cosmos); a preset without one pretrains it here, so that the G2R
        targets of joint training are a trained generator's states from its first step."""
        cfg = self.config
        if cfg.loss.variant != "video-only" or "generator" not in self.components:
            raise ValueError(f"the generator warm-up trains the video-only generator, not variant {cfg.loss.variant!r}")
        self._check_views(batch.views)
        batch_size = next(iter(batch.views.values())).shape[0]
        text = batch.text.to(self.device) if batch.text is not None else self.encode_text(batch.instruction, batch_size)
        with torch.no_grad():  # frozen VAE
            latents = self._future_latents(batch)
        sigmas = self.generator_schedule.sample_training_sigmas(batch_size, self.device, generator)
        noise = _randn_like(latents, generator)
        out = self._teacher_forced(latents, sigmas, noise, text, z=None, taps=())
        loss_r2g = r2g_loss(out.velocity[:, :, 1:], velocity_target(latents, noise)[:, :, 1:])
        zero = loss_r2g.new_zeros(())
        return Losses(total=loss_r2g, g2r=zero, r2g=loss_r2g, action=zero)

    def compute_losses(self, batch: EnfoldBatch, generator: torch.Generator | None = None) -> Losses:
        """L = lambda_G2R L_G2R + lambda_R2G L_R2G + lambda_task L_task (all 1 in the paper) with the gradient routes
        of Eq. (gradient_flow)."""
        cfg = self.config
        needed = training_components(cfg)
        if not set(needed) <= set(self.components):
            raise RuntimeError(f"training needs components {needed}; this model was built with {self.components}")
        self._check_batch(batch)
        batch_size, device = batch.state.shape[0], self.device
        text = batch.text.to(device) if batch.text is not None else self.encode_text(batch.instruction, batch_size)
        state, actions = batch.state.to(device).float(), batch.actions.to(device).float()
        variant = cfg.loss.variant
        task_views = batch.views if batch.task_views is None else batch.task_views  # training.task_shift's
        # action-only's encoder is on the task's route, so it reads the task's views; Enfold's U sees them as recorded
        encoded = self.encoder(self.canvas(task_views if variant == "action-only" else batch.views), text.pooled)
        zero = encoded.z.new_zeros(())
        z_task_input = encoded.z
        if variant != "action-only" and batch.task_views is not None:  # the head reads U of its own views
            with torch.no_grad():
                z_task_input = self.encoder(self.canvas(task_views), text.pooled).z

        # ---- Eq. (gradient_flow): the only stop-gradients of Enfold -------------------------------------------
        z_for_generator = None if variant == "video-only" else encoded.z.detach()  # R2G never shapes U
        z_for_task = encoded.z if variant == "action-only" else z_task_input.detach()  # the task head is a readout
        # (the G2R target is detached below: G2R trains U and F only, never G)

        loss_g2r = loss_r2g = zero
        if cfg.uses_generator:
            # G2R + R2G: one teacher-forced generator pass over the real future at noise level t
            with torch.no_grad():  # frozen VAE
                latents = self._future_latents(batch)
            sigmas = self.generator_schedule.sample_training_sigmas(batch_size, device, generator)
            noise = _randn_like(latents, generator)
            out = self._teacher_forced(latents, sigmas, noise, text, z_for_generator, cfg.teacher_taps)
            num_condition_tokens = latents.shape[-2] * latents.shape[-1] // _spatial_patch(cfg)
            target = g2r_target(out.taps, num_condition_tokens).detach()  # sg(r_t^G)
            prediction = self.prediction_head(encoded.multi_level, sigmas)
            loss_g2r = g2r_loss(prediction, target, cfg.loss.smooth_l1_beta)
            loss_r2g = r2g_loss(out.velocity[:, :, 1:], velocity_target(latents, noise)[:, :, 1:])
        elif variant == "future-pixels":
            target = future_pixel_target(self._future_clip(batch), cfg)  # data: nothing to stop
            prediction = self.prediction_head(encoded.multi_level, torch.zeros(batch_size, device=device))
            loss_g2r = g2r_loss(prediction, target, cfg.loss.smooth_l1_beta)

        # task: flow matching of the action chunk from z (detached unless action-only) and the state
        loss_action = self._task_loss(z_for_task, state, actions, batch, generator)

        total = cfg.loss.lambda_g2r * loss_g2r + cfg.loss.lambda_r2g * loss_r2g + cfg.loss.lambda_task * loss_action
        return Losses(total=total, g2r=loss_g2r, r2g=loss_r2g, action=loss_action)

    def head_losses(self, batch: EnfoldBatch, generator: torch.Generator | None = None) -> Losses:
        """The action-head stage: the task loss alone, read from a still encoder (loaded, frozen, no gradient).

        In joint training the head fits a z that G2R keeps moving; here it fits the z that training settled on."""
        self._check_batch(batch)
        batch_size, device = batch.state.shape[0], self.device
        text = batch.text.to(device) if batch.text is not None else self.encode_text(batch.instruction, batch_size)
        state, actions = batch.state.to(device).float(), batch.actions.to(device).float()
        task_views = batch.views if batch.task_views is None else batch.task_views
        with torch.no_grad():  # sg(z): nothing but the head trains in this stage
            z = self.encoder(self.canvas(task_views), text.pooled).z
        loss_action = self._task_loss(z, state, actions, batch, generator)
        zero = loss_action.new_zeros(())
        return Losses(total=self.config.loss.lambda_task * loss_action, g2r=zero, r2g=zero, action=loss_action)

    def _task_loss(
        self,
        z: torch.Tensor,
        state: torch.Tensor,
        actions: torch.Tensor,
        batch: EnfoldBatch,
        generator: torch.Generator | None,
    ) -> torch.Tensor:
        """Flow matching of the action chunk from z and the state (k = loss.action_samples draws of (t, noise) per
        window share the window's prefix keys/values)."""
        k, batch_size, device = self.config.loss.action_samples, state.shape[0], state.device
        context = [(_repeat(key, k), _repeat(value, k)) for key, value in self.action_head.context(z, state)]
        actions, mask = _repeat(actions, k), _repeat(_action_mask(batch, device), k)
        sigmas = self.action_head.schedule.sample_training_sigmas(batch_size * k, device, generator)
        noise = _randn_like(actions, generator)
        velocity = self.action_head.velocity(add_noise(actions, noise, sigmas), sigmas, context)
        return action_loss(velocity, velocity_target(actions, noise), mask)

    def _teacher_forced(
        self,
        latents: torch.Tensor,
        sigmas: torch.Tensor,
        noise: torch.Tensor,
        text: TextFeatures,
        z: torch.Tensor | None,
        taps: tuple[int, ...],
    ) -> GeneratorOutput:
        """One generator pass over the real future noised to `sigmas`, the conditioning frame kept clean."""
        frame_sigmas, condition_mask = self.frame_conditioning(sigmas, latents)
        noisy = torch.where(condition_mask.bool(), latents, add_noise(latents, noise, sigmas))
        return self.generator(noisy, frame_sigmas, condition_mask, text.tokens, text.mask, z, taps=taps)

    def _check_batch(self, batch: EnfoldBatch) -> None:
        cfg = self.config
        self._check_views(batch.views)
        batch_size = batch.state.shape[0]
        self._check_vector(batch.state, cfg.state_input_dim, "state" + _history_note(cfg), 2)
        self._check_vector(batch.actions, cfg.action_head.action_dim, "actions", 3)
        if batch.actions.shape[:2] != (batch_size, cfg.temporal.action_horizon):
            raise ValueError(
                f"actions have shape {tuple(batch.actions.shape)}; expected "
                f"({batch_size}, {cfg.temporal.action_horizon}, {cfg.action_head.action_dim})"
            )
        if batch.task_views is not None:
            self._check_views(batch.task_views, "task_views")
        if batch.action_labelled is not None:
            if tuple(batch.action_labelled.shape) != (batch_size,):
                raise ValueError(
                    f"action_labelled has shape {tuple(batch.action_labelled.shape)}; expected ({batch_size},)"
                )
            unlabelled = int((~batch.action_labelled.bool()).sum())
            if unlabelled and cfg.loss.variant == "action-only":
                raise ValueError(
                    f"variant 'action-only' trains the encoder from actions alone; {unlabelled} of the batch's "
                    f"{batch_size} windows are action-free video"
                )

    def _future_clip(self, batch: EnfoldBatch) -> torch.Tensor:
        """(B, 3, 1 + F, H, W) canvas clip in [0, 1] from the per-view video of the batch."""
        cfg = self.config
        if batch.video is None:
            raise ValueError("training needs the future clip: pass `video` (per view) or precomputed `video_latents`")
        self._check_views(batch.video, "video")
        expected_frames = 1 + cfg.temporal.vae_future_frames
        frames = {v.shape[-4] for v in batch.video.values()}
        if frames != {expected_frames}:
            raise ValueError(
                f"video clips have {sorted(frames)} frames; preset {cfg.name!r} expects "
                f"{expected_frames} (current + {cfg.temporal.vae_future_frames} at stride "
                f"{cfg.temporal.video_stride})"
            )
        return self.canvas(batch.video).transpose(1, 2)

    def _future_latents(self, batch: EnfoldBatch) -> torch.Tensor:
        cfg = self.config
        if batch.video_latents is not None:
            latents = batch.video_latents.to(self.device).float()
            h, w = cfg.canvas_size
            s = cfg.vae.spatial_compression
            want = (cfg.vae.z_dim, cfg.latent_frames, h // s, w // s)
            if tuple(latents.shape[1:]) != want:
                raise ValueError(
                    f"video_latents have shape {tuple(latents.shape)}; expected (B, {', '.join(map(str, want))})"
                )
            return latents
        return self.vae.encode(self._future_clip(batch))

    def frame_conditioning(self, sigmas: torch.Tensor, latents: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-frame noise levels (the clean conditioning frame at `conditioning_sigma`) and the condition mask."""
        batch, _, frames, h, w = latents.shape
        is_condition = torch.zeros(frames, device=latents.device, dtype=latents.dtype)
        is_condition[0] = 1.0
        frame_sigmas = torch.where(
            is_condition.bool(),
            torch.full_like(is_condition, self.config.generator.conditioning_sigma),
            sigmas[:, None],
        )
        condition_mask = is_condition.view(1, 1, frames, 1, 1).expand(batch, 1, frames, h, w)
        return frame_sigmas, condition_mask

    def enable_gradient_checkpointing(self, encoder: bool = True, generator: bool = True) -> None:
        """Recompute block activations in backward (the libraries' own mechanisms): memory for compute."""
        if encoder:
            self.encoder.vit.activation_checkpointing_enable()
        if generator and "generator" in self.components:
            self.generator.transformer.enable_gradient_checkpointing()

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    # --- inference ------------------------------------------------------------------------------------------------

    def prepare_observation(self, observation: Mapping[str, Any]) -> tuple[torch.Tensor, torch.Tensor | None, int]:
        """(canvas, state or None, batch size) of an observation whose views are at the config's sizes."""
        if not isinstance(observation, Mapping) or "views" not in observation:
            raise ValueError("observation must be a mapping with 'views' (name -> image) and 'state'")
        views = (
            {k: batched_image(v) for k, v in observation["views"].items()}
            if isinstance(observation["views"], Mapping)
            else observation["views"]
        )
        self._check_views(views, "observation['views']")
        batch_size = next(iter(views.values())).shape[0]
        state = observation.get("state")
        if state is not None:
            state = torch.as_tensor(np.asarray(state) if not torch.is_tensor(state) else state).float()
            state = state.unsqueeze(0) if state.ndim == 1 else state
            name = "observation['state']" + _history_note(self.config)
            self._check_vector(state, self.config.state_input_dim, name, 2)
            state = state.to(self.device)
        return self.canvas(views), state, batch_size

    @torch.no_grad()
    def act(
        self,
        observation: Mapping[str, Any],
        instruction: str | list[str] | None,
        num_steps: int | None = None,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """An action chunk (B, horizon, action_dim) in the model's (normalized) action space: U and D only."""
        canvas, state, batch_size = self.prepare_observation(observation)
        if state is None:
            raise ValueError("observation['state'] is missing: the action head reads the proprioceptive state")
        text = self.encode_text(instruction, batch_size)
        z = self.encoder(canvas, text.pooled).z
        return self.action_head.sample(z, state, num_steps, noise, generator)

    @torch.no_grad()
    def imagine(
        self,
        observation: Mapping[str, Any],
        instruction: str | list[str] | None,
        num_steps: int | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Sample p(y | c, e, z) and decode it: (B, 3, 1 + F, H, W) in [0, 1], the current frame first."""
        if not {"generator", "vae"} <= set(self.components):
            raise RuntimeError("imagine needs the generator and the VAE; load the full checkpoint, not the control one")
        canvas, _, batch_size = self.prepare_observation(observation)
        text = self.encode_text(instruction, batch_size)
        z = self.encoder(canvas, text.pooled).z if self.generator.z_proj is not None else None  # video-only: no z
        condition = self.vae.encode(canvas.unsqueeze(2))  # the causal VAE encodes the first frame on its own
        b, c, _, h, w = condition.shape
        noise = torch.randn((b, c, self.config.latent_frames - 1, h, w), generator=generator).to(condition)

        def velocity(future: torch.Tensor, sigmas: torch.Tensor) -> torch.Tensor:
            clip = torch.cat([condition, future], 2)
            frame_sigmas, mask = self.frame_conditioning(sigmas, clip)
            return self.generator(clip, frame_sigmas, mask, text.tokens, text.mask, z).velocity[:, :, 1:]

        sigmas = self.generator_schedule.inference_sigmas(
            num_steps or self.config.generator.sampling_steps, condition.device
        )
        future = euler_sample(velocity, noise, sigmas)
        return self.vae.decode(torch.cat([condition, future], 2))

    # --- checkpoints ----------------------------------------------------------------------------------------------

    def save_pretrained(
        self,
        directory: str | Path,
        components: Iterable[str] | None = None,
        state_dict: Mapping[str, torch.Tensor] | None = None,
    ) -> Path:
        """config.json + model.safetensors holding `components` (all built ones by default; CONTROL for export).

        `state_dict`: the weights to write instead of `self.state_dict()` (a sharded model's gathered ones)."""
        components = tuple(components or self.components)
        missing = set(components) - set(self.components)
        if missing:
            raise ValueError(f"cannot save {sorted(missing)}: not built in this model")
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        self.config.save(directory / CONFIG_NAME)
        state_dict = self.state_dict() if state_dict is None else state_dict
        state = {k: v.detach().contiguous() for k, v in state_dict.items() if k.split(".")[0] in components}
        save_file(
            state,
            directory / WEIGHTS_NAME,
            metadata={"format": FORMAT_VERSION, "components": json.dumps(list(components))},
        )
        return directory

    @classmethod
    def from_pretrained(
        cls,
        directory: str | Path,
        components: Iterable[str] | None = None,
        device: torch.device | str = "cpu",
        text_encoder: HFTextEncoder | CachedTextEncoder | None = None,
    ) -> Enfold:
        """Build only `components` and load them from an Enfold checkpoint; CONTROL never builds G or the VAE."""
        directory = Path(directory)
        weights = directory / WEIGHTS_NAME
        if not weights.is_file():
            raise FileNotFoundError(f"{directory} is not an Enfold checkpoint: {WEIGHTS_NAME} is missing")
        check_checkpoint_format(weights)
        config = _without_pretrained_paths(EnfoldConfig.load(directory / CONFIG_NAME))
        with torch.device(device):
            model = cls(config, components, text_encoder=text_encoder)
        wanted = model.state_dict()
        with safe_open(weights, framework="pt", device=str(device)) as f:
            available = set(f.keys())
            saved = json.loads((f.metadata() or {}).get("components", "[]"))
            absent = sorted(k for k in wanted if k not in available)
            if absent:
                raise ValueError(
                    f"{weights} holds components {saved} and lacks {len(absent)} tensors of "
                    f"{model.components}, e.g. {absent[:3]}"
                )
            state = {k: f.get_tensor(k) for k in wanted}
        wrong = [
            f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(v.shape)}"
            for k, v in wanted.items()
            if state[k].shape != v.shape
        ]
        if wrong:
            raise ValueError(f"{weights} does not fit its config.json: " + "; ".join(wrong[:5]))
        model.load_state_dict(state, strict=True)
        return model.eval()


def _without_pretrained_paths(config: EnfoldConfig) -> EnfoldConfig:
    """Weights of an Enfold checkpoint come from its own file, never again from the original pretrained dirs."""
    return config.replace(
        encoder=dataclasses.replace(config.encoder, pretrained=None),
        generator=dataclasses.replace(config.generator, pretrained=None),
        vae=dataclasses.replace(config.vae, pretrained=None),
    )


def _spatial_patch(config: EnfoldConfig) -> int:
    _, ph, pw = config.generator.patch_size
    return ph * pw


def _repeat(x: torch.Tensor | None, k: int) -> torch.Tensor | None:
    """Each window's rows k times in a row (k flow draws per window); None and k = 1 pass through."""
    return x if x is None or k == 1 else x.repeat_interleave(k, dim=0)


def _randn_like(x: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    return torch.randn(x.shape, generator=generator, dtype=x.dtype, device="cpu").to(x.device)
