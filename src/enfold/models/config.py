"""Typed, frozen configuration of an Enfold model and its named presets.

One preset owns every size, horizon, stride, view layout and tap list; modules read them from here and nowhere else.
Paper values come from shared/paper/enfold.tex, Appendix B, Table "training_configuration".
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import re
import types
import typing
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_type_hints


@dataclass(frozen=True)
class ViewLayout:
    """One camera view and where it sits on the shared canvas that the encoder and the generator see."""

    name: str
    height: int
    width: int
    top: int = 0
    left: int = 0


@dataclass(frozen=True)
class EncoderConfig:
    """Predictive encoder U: a DINOv3 ViT with instruction tokens inserted into its stream."""

    hidden_size: int = 1280
    num_layers: int = 32
    num_heads: int = 20
    intermediate_size: int = 5120
    num_register_tokens: int = 4
    patch_size: int = 16
    use_gated_mlp: bool = True
    layerscale_value: float = 1.0
    rope_theta: float = 100.0
    text_insert_layer: int = 8  # instruction tokens join the stream before this block (0-based)
    tap_layers: tuple[int, ...] = (7, 15, 23, 31)  # block outputs concatenated for the prediction head
    stem: str = "patch"  # "patch": DINOv3's patch embedding; "conv": early convolutions (models/encoder.py)
    stem_channels: tuple[int, ...] = (32, 64, 128)  # conv stem: one 4x4 stride-2 layer per halving of patch_size
    pretrained: str | None = None  # local DINOv3ViTModel directory (transformers format)


@dataclass(frozen=True)
class TextConfig:
    """Frozen instruction encoder. `source` is "minilm" (the packaged all-MiniLM-L6-v2) or a local directory."""

    source: str = "minilm"
    pooled_dim: int = 384  # mean-pooled feature read by the encoder
    token_dim: int = 384  # per-token feature read by the generator's cross-attention
    token_layers: str = "last"  # "last" hidden state, or "all" hidden layers concatenated (Cosmos-Predict 2.5 style)
    max_length: int = 64


@dataclass(frozen=True)
class GeneratorConfig:
    """Video generator G: diffusers' CosmosTransformer3DModel over Wan-VAE latents."""

    num_layers: int = 28
    num_heads: int = 16
    head_dim: int = 128
    mlp_ratio: float = 4.0
    text_embed_dim: int = 1024  # cross-attention width
    adaln_lora_dim: int = 256
    patch_size: tuple[int, int, int] = (1, 2, 2)
    rope_scale: tuple[float, float, float] = (1.0, 3.0, 3.0)
    max_size: tuple[int, int, int] = (128, 240, 240)
    tap_layers: tuple[int, ...] = (7, 15, 23, 27)  # block outputs that form the G2R target
    flow_shift: float = 5.0
    sampling_steps: int = 35  # Euler steps of `imagine`
    conditioning_sigma: float = 1e-4  # noise level the clean conditioning frame is presented at (Cosmos-Predict 2.5)
    pretrained: str | None = None  # local diffusers directory (the transformer, or a pipeline with transformer/)

    @property
    def hidden_size(self) -> int:
        return self.num_heads * self.head_dim


@dataclass(frozen=True)
class VAEConfig:
    """Frozen AutoencoderKLWan (Wan 2.1, the tokenizer of Cosmos-Predict 2.5)."""

    base_dim: int = 96
    z_dim: int = 16
    dim_mult: tuple[int, ...] = (1, 2, 4, 4)
    num_res_blocks: int = 2
    temporal_downsample: tuple[bool, ...] = (False, True, True)
    pretrained: str | None = None  # local diffusers directory (the VAE, or a pipeline with vae/)

    @property
    def spatial_compression(self) -> int:
        return 2 ** (len(self.dim_mult) - 1)

    @property
    def temporal_compression(self) -> int:
        return 2 ** sum(self.temporal_downsample)


@dataclass(frozen=True)
class PredictionHeadConfig:
    """Timestep-conditioned prediction head F: multi-level encoder tokens -> generator-state target."""

    num_layers: int = 10
    hidden_size: int = 1024
    num_heads: int = 16
    mlp_ratio: float = 4.0
    time_embed_dim: int = 256


@dataclass(frozen=True)
class ActionHeadConfig:
    """Flow-matching action head D, reading sg(z) and the proprioceptive state."""

    num_layers: int = 10
    hidden_size: int = 1024
    num_heads: int = 16
    mlp_ratio: float = 4.0
    time_embed_dim: int = 256
    action_dim: int = 7
    state_dim: int = 8
    num_train_timesteps: int = 1000
    flow_shift: float = 5.0
    sampling_steps: int = 10
    # Sampling starts from N(0, I) times this: 1 is the flow as trained; < 1 starts nearer the mean path (0: one
    # deterministic chunk per observation), which trades the chunks' diversity for precision.
    noise_scale: float = 1.0
    z_merge: int = 1  # k > 1: each k x k block of z's patch tokens is one input token (concatenated, then projected)
    # "sincos": a fixed 2D sine-cosine code of each (merged) z token's row and column is added after the projection.
    # RoPE moves only queries and keys, so without it an attended token's value says what is there, never where.
    z_position: str = "none"
    # K > 0: a spatial-softmax readout (Levine et al. 2016; robomimic, Diffusion Policy): K learned score maps over
    # z's patch grid, each map's softmax-expected (row, column) on the canvas, enter as one more prefix token. It says
    # where small things are as numbers, which the token values do not. Measured at the demo's recipe (K 16): no gain
    # for either policy, and push's first chunk still does not move with the puck (README, "The recipe").
    keypoints: int = 0
    # False: the head reads no proprioceptive state token, only z. With the hand's position as input a head can fit
    # a task's few demonstrations by where the hand is and never look at the object. Measured at the demo's recipe
    # over three seeds: no gain for either policy (README, "The recipe").
    reads_state: bool = True


@dataclass(frozen=True)
class TemporalConfig:
    """Horizons of one training window."""

    action_horizon: int = 32  # action chunk length
    video_future_frames: int = 32  # raw future frames covered by the generator's clip
    video_stride: int = 4  # temporal subsampling of that future before the VAE
    replan_steps: int = 10  # actions executed before replanning
    # Proprioceptive states the action head reads: the current one and the K - 1 before it, `replan_steps` frames
    # apart, which are the states a policy was given at its previous calls (before an episode's start: its first).
    state_history: int = 1

    @property
    def vae_future_frames(self) -> int:
        return self.video_future_frames // self.video_stride


@dataclass(frozen=True)
class DataConfig:
    """Which dataset features feed the model, and how states/actions are normalized."""

    state_key: str = "observation.state"
    action_key: str = "action"
    image_key_prefix: str = "observation.images."  # view `v` reads the feature image_key_prefix + v
    normalization: str = "mean_std"  # or "quantile" (q01/q99 to [-1, 1])
    # how a camera frame of another size becomes its view (enfold.processor.fit_frames): "resize" scales it to the
    # view's size whatever its aspect; "crop" first cuts the centre to the view's aspect ratio, then scales
    image_fit: str = "resize"
    fps: int | None = None  # the dataset's frame rate (horizons and strides count frames); None: not checked
    instruction: str | None = None  # what an observation without an instruction is told (a one-task dataset's task)

    def image_key(self, view: str) -> str:
        return self.image_key_prefix + view


IMAGE_FITS = ("resize", "crop")
VARIANTS = ("multi-level", "single-level", "future-pixels", "action-only", "video-only")
Z_POSITIONS = ("none", "sincos")  # action_head.z_position


@dataclass(frozen=True)
class LossConfig:
    """The objective. `variant` selects the paper's ablations (Tables target_ablation, world_modeling_ability):
    multi-level (Enfold), single-level (one teacher block), future-pixels (F predicts the future frames),
    action-only (no G2R; the action loss trains the encoder), video-only (the generator without z)."""

    lambda_g2r: float = 1.0  # 0 leaves the encoder as initialised (a control: what a frozen random encoder gives)
    lambda_r2g: float = 1.0
    lambda_task: float = 1.0
    smooth_l1_beta: float = 1.0
    variant: str = "multi-level"
    single_level_tap: int | None = None  # the teacher block of "single-level"; None: the last of tap_layers
    # Flow draws (t, noise) of the action loss per training window, all on the window's one z: the head's loss
    # is averaged over k noisy chunks for the price of k action suffixes (the prefix is computed once).
    action_samples: int = 1


@dataclass(frozen=True)
class TrainingConfig:
    """Optimisation settings recorded with the preset (the trainer reads them)."""

    global_batch_size: int = 128
    epochs: int = 10
    steps: int = 21_700
    learning_rate: float = 1e-4
    weight_decay: float = 0.01
    precision: str = "bf16"
    random_shift: int = 0  # DrQ augmentation: pad each view by this many pixels, crop back at a random offset
    # DrQ for the task route alone: Enfold's head reads z of a shifted copy (a second, gradient-free encoder pass) while
    # U, G2R and the teacher see the scene where it is (a latent cache stays consistent); action-only's encoder, on
    # the task route, reads the shifted copy itself
    task_shift: int = 0
    # the last this share of joint training's steps trains the action head alone over the then-still encoder (the
    # action-head stage inside the run: z stops moving under the head, and those steps run no generator)
    head_tail: float = 0.0
    # the head tail starts its own warm-up and cosine from the peak rate (a warm restart): joint training anneals over
    # the steps before it, and the head alone then trains at the full rate, as the separate action-head stage does
    tail_restart: bool = False


@dataclass(frozen=True)
class EnfoldConfig:
    name: str
    views: tuple[ViewLayout, ...]
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    text: TextConfig = field(default_factory=TextConfig)
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    vae: VAEConfig = field(default_factory=VAEConfig)
    prediction_head: PredictionHeadConfig = field(default_factory=PredictionHeadConfig)
    action_head: ActionHeadConfig = field(default_factory=ActionHeadConfig)
    temporal: TemporalConfig = field(default_factory=TemporalConfig)
    data: DataConfig = field(default_factory=DataConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)

    def __post_init__(self) -> None:
        _validate(self)

    # --- derived geometry: computed here once so no module re-derives it ---------------------------------------

    @property
    def canvas_size(self) -> tuple[int, int]:
        """(height, width) of the canvas the views are tiled on."""
        return (
            max(v.top + v.height for v in self.views),
            max(v.left + v.width for v in self.views),
        )

    @property
    def view_names(self) -> tuple[str, ...]:
        return tuple(v.name for v in self.views)

    @property
    def encoder_grid(self) -> tuple[int, int]:
        h, w = self.canvas_size
        return h // self.encoder.patch_size, w // self.encoder.patch_size

    @property
    def state_input_dim(self) -> int:
        """Width of the state the action head reads: `state_history` proprioceptive states, oldest first."""
        return self.action_head.state_dim * self.temporal.state_history

    @property
    def latent_frames(self) -> int:
        """Latent frames of one clip: the conditioning frame plus the compressed future."""
        return 1 + self.temporal.vae_future_frames // self.vae.temporal_compression

    @property
    def generator_grid(self) -> tuple[int, int, int]:
        """(T, H, W) token grid of the generator's future latents: the G2R target grid."""
        h, w = self.canvas_size
        s = self.vae.spatial_compression
        _, ph, pw = self.generator.patch_size
        return self.latent_frames - 1, h // s // ph, w // s // pw

    @property
    def teacher_taps(self) -> tuple[int, ...]:
        """Generator blocks whose outputs form the G2R target under this variant."""
        variant = self.loss.variant
        if variant in ("multi-level", "video-only"):
            return self.generator.tap_layers
        if variant == "single-level":
            tap = self.loss.single_level_tap
            return (self.generator.tap_layers[-1] if tap is None else tap,)
        return ()

    @property
    def uses_generator(self) -> bool:
        """Whether training runs the generator (the future-pixels and action-only ablations do without it)."""
        return self.loss.variant not in ("future-pixels", "action-only")

    @property
    def g2r_target_dim(self) -> int:
        if self.loss.variant == "future-pixels":  # the raw frames under one generator token
            s, (_, ph, pw) = self.vae.spatial_compression, self.generator.patch_size
            return self.vae.temporal_compression * 3 * (s * ph) * (s * pw)
        return len(self.teacher_taps) * self.generator.hidden_size

    @property
    def multi_level_dim(self) -> int:
        return len(self.encoder.tap_layers) * self.encoder.hidden_size

    # --- (de)serialisation ---------------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EnfoldConfig:
        return _from_dict(cls, data, "config")

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> EnfoldConfig:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not valid JSON ({err})") from err
        try:
            return cls.from_dict(data)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{path}: {err}") from err

    def replace(self, **changes: Any) -> EnfoldConfig:
        return dataclasses.replace(self, **changes)


def _from_dict(cls: type, data: Any, where: str) -> Any:
    """`cls` from its JSON form; every leaf is checked against its field's type (`_typed`), and an unknown key is an
    error naming the nearest known ones."""
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected an object, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = get_type_hints(cls)
    unknown = sorted(set(data) - set(fields))
    if unknown:
        prefix = where.partition(".")[2]
        prefix = re.sub(r"\[\d+\]", "", prefix)
        known = [f"{prefix}.{k}" if prefix else k for k in fields]
        wrong = [f"{prefix}.{k}" if prefix else k for k in unknown]
        near = sorted({n for k in wrong for n in difflib.get_close_matches(k, known, n=3, cutoff=0.5)})
        hint = f"; did you mean {', '.join(near)}?" if near else f"; known keys here: {', '.join(known)}"
        raise ValueError(f"unknown config key{'s' * (len(wrong) > 1)} {', '.join(map(repr, wrong))}{hint}")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        kind = _NESTED.get((cls.__name__, name))
        key = f"{where}.{name}".partition(".")[2]
        if kind is ViewLayout:
            if not isinstance(value, (list, tuple)):
                raise ValueError(f"config key {key!r} takes a list of views, got {value!r}")
            kwargs[name] = tuple(_from_dict(ViewLayout, v, f"{where}.{name}[{i}]") for i, v in enumerate(value))
        elif kind is not None:
            kwargs[name] = _from_dict(kind, value, f"{where}.{name}")
        else:
            kwargs[name] = _typed(value, hints[name], key)
    return cls(**kwargs)


_NESTED: dict[tuple[str, str], type] = {
    ("EnfoldConfig", "views"): ViewLayout,
    ("EnfoldConfig", "encoder"): EncoderConfig,
    ("EnfoldConfig", "text"): TextConfig,
    ("EnfoldConfig", "generator"): GeneratorConfig,
    ("EnfoldConfig", "vae"): VAEConfig,
    ("EnfoldConfig", "prediction_head"): PredictionHeadConfig,
    ("EnfoldConfig", "action_head"): ActionHeadConfig,
    ("EnfoldConfig", "temporal"): TemporalConfig,
    ("EnfoldConfig", "data"): DataConfig,
    ("EnfoldConfig", "loss"): LossConfig,
    ("EnfoldConfig", "training"): TrainingConfig,
}


def check_noise_scale(value: float, what: str = "noise_scale") -> float:
    """`value` if it is a valid scale of the action flow's initial noise, in [0, 1]; else a ValueError naming `what`."""
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{what} must be in [0, 1], got {value}")
    return value


def check_sampling_steps(value: int, what: str = "sampling_steps") -> int:
    """`value` if it is a valid number of Euler steps of a flow (an int >= 1); else a ValueError naming `what`."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{what} must be an integer >= 1, got {value!r}")
    return value


def _validate(config: EnfoldConfig) -> None:
    name = f"preset {config.name!r}"
    if not config.views:
        raise ValueError(f"{name}: at least one camera view is required")
    if len(set(config.view_names)) != len(config.views):
        raise ValueError(f"{name}: view names must be unique, got {list(config.view_names)}")
    h, w = config.canvas_size
    p = config.encoder.patch_size
    if h % p or w % p:
        raise ValueError(f"{name}: canvas {h}x{w} is not divisible by the encoder patch size {p}")
    vae = config.vae
    if len(vae.temporal_downsample) != len(vae.dim_mult) - 1:  # Wan reads one flag per downsampling stage
        raise ValueError(
            f"{name}: vae.temporal_downsample needs one entry per downsampling stage, len(vae.dim_mult) - 1 = "
            f"{len(vae.dim_mult) - 1}; got {list(vae.temporal_downsample)} for vae.dim_mult {list(vae.dim_mult)}"
        )
    s = vae.spatial_compression
    _, ph, pw = config.generator.patch_size
    if h % (s * ph) or w % (s * pw):
        raise ValueError(f"{name}: canvas {h}x{w} is not divisible by VAE compression x generator patch ({s * ph})")
    enc = config.encoder
    if enc.stem not in ("patch", "conv"):
        raise ValueError(f"{name}: encoder.stem must be 'patch' or 'conv', got {enc.stem!r}")
    if enc.stem == "conv":
        if 2 ** len(enc.stem_channels) != p:
            raise ValueError(
                f"{name}: a conv stem needs one stride-2 layer per halving of the patch size {p}: "
                f"log2({p}) channels, got encoder.stem_channels {list(enc.stem_channels)}"
            )
        if enc.pretrained:
            raise ValueError(f"{name}: a pretrained DINOv3 keeps its own patch embedding (encoder.stem 'patch')")
    for field_name, layers in (("tap_layers", enc.tap_layers), ("text_insert_layer", (enc.text_insert_layer,))):
        for layer in layers:
            if not 0 <= layer < enc.num_layers:
                raise ValueError(
                    f"{name}: encoder layer {layer} outside 0..{enc.num_layers - 1} (encoder.{field_name} "
                    f"{list(layers) if len(layers) > 1 else layer}, beyond encoder.num_layers {enc.num_layers})"
                )
    for layer in config.generator.tap_layers:
        if not 0 <= layer < config.generator.num_layers:
            raise ValueError(
                f"{name}: generator tap {layer} outside 0..{config.generator.num_layers - 1} (generator.tap_layers "
                f"{list(config.generator.tap_layers)}, beyond generator.num_layers {config.generator.num_layers})"
            )
    t = config.temporal
    if t.video_future_frames % t.video_stride:
        raise ValueError(
            f"{name}: video_future_frames {t.video_future_frames} not divisible by stride {t.video_stride}"
        )
    if t.vae_future_frames % config.vae.temporal_compression:
        raise ValueError(
            f"{name}: {t.vae_future_frames} future VAE frames not divisible by the VAE's temporal compression "
            f"{config.vae.temporal_compression}"
        )
    if config.loss.action_samples < 1:
        raise ValueError(f"{name}: loss.action_samples must be >= 1, got {config.loss.action_samples}")
    if config.loss.variant not in VARIANTS:
        raise ValueError(f"{name}: loss.variant {config.loss.variant!r} is not one of {VARIANTS}")
    for layer in config.teacher_taps:
        if not 0 <= layer < config.generator.num_layers:
            raise ValueError(f"{name}: teacher block {layer} outside 0..{config.generator.num_layers - 1}")
    tr = config.training
    if tr.random_shift < 0 or tr.task_shift < 0:
        raise ValueError(f"{name}: training.random_shift and training.task_shift are paddings in pixels, >= 0")
    if not 0.0 <= tr.head_tail < 1.0:
        raise ValueError(f"{name}: training.head_tail is a share of the steps, in [0, 1), got {tr.head_tail}")
    if tr.tail_restart and not tr.head_tail:
        raise ValueError(f"{name}: training.tail_restart restarts the rate for the head tail; set training.head_tail")
    if tr.task_shift and tr.random_shift:
        raise ValueError(f"{name}: training.task_shift shifts the task head's input only; random_shift shifts all")
    if config.data.normalization not in ("mean_std", "quantile"):
        raise ValueError(f"{name}: data.normalization must be 'mean_std' or 'quantile'")
    if config.data.image_fit not in IMAGE_FITS:
        raise ValueError(f"{name}: data.image_fit must be one of {IMAGE_FITS}, got {config.data.image_fit!r}")
    if config.data.fps is not None and config.data.fps <= 0:
        raise ValueError(f"{name}: data.fps must be positive, got {config.data.fps}")
    k, step = config.action_head.z_merge, p * config.action_head.z_merge
    if k < 1 or any(v.height % step or v.width % step or v.top % step or v.left % step for v in config.views):
        raise ValueError(
            f"{name}: action_head.z_merge {k} must tile every view's patch grid (each view's size and offset a "
            f"multiple of {p * k} px), so that no merged token spans two views"
        )
    if config.action_head.keypoints < 0:
        raise ValueError(f"{name}: action_head.keypoints must be >= 0, got {config.action_head.keypoints}")
    if config.action_head.z_position not in Z_POSITIONS:
        raise ValueError(
            f"{name}: action_head.z_position must be one of {Z_POSITIONS}, got {config.action_head.z_position!r}"
        )
    check_noise_scale(config.action_head.noise_scale, f"{name}: action_head.noise_scale")
    check_sampling_steps(config.action_head.sampling_steps, f"{name}: action_head.sampling_steps")
    if not 0 < t.replan_steps <= t.action_horizon:
        raise ValueError(f"{name}: replan_steps must be in 1..{t.action_horizon}")
    if t.state_history < 1:
        raise ValueError(
            f"{name}: temporal.state_history must be at least 1 (the current state), got {t.state_history}"
        )
    if enc.hidden_size % enc.num_heads:
        raise ValueError(f"{name}: encoder hidden_size {enc.hidden_size} not divisible by {enc.num_heads} heads")
    for head_name in ("prediction_head", "action_head"):
        head = getattr(config, head_name)
        if head.hidden_size % head.num_heads or (head.hidden_size // head.num_heads) % 2:
            raise ValueError(f"{name}: {head_name} head width must be even and divide hidden_size")


# --- presets ---------------------------------------------------------------------------------------------------

# Cosmos-Reason1-7B: hidden 3584 mean-pooled for the encoder; all 28 layers concatenated (100352) for the generator,
# which is what Cosmos-Predict 2.5's cross-attention projection reads.
_REASON1 = TextConfig(
    source="nvidia/Cosmos-Reason1-7B", pooled_dim=3584, token_dim=28 * 3584, token_layers="all", max_length=128
)


def _paper(name: str, views: tuple[ViewLayout, ...], action_dim: int, state_dim: int, **over: Any) -> EnfoldConfig:
    return EnfoldConfig(
        name=name,
        views=views,
        text=_REASON1,
        action_head=ActionHeadConfig(
            num_layers=over.pop("action_layers", 10), action_dim=action_dim, state_dim=state_dim
        ),
        **over,
    )


PRESETS: dict[str, EnfoldConfig] = {
    # LIBERO: front + wrist, 224x224 each, side by side on a 224x448 canvas.
    "paper-libero": _paper(
        "paper-libero",
        (ViewLayout("front", 224, 224, 0, 0), ViewLayout("wrist", 224, 224, 0, 224)),
        action_dim=7,
        state_dim=8,
    ),
    # RoboTwin 2.0: front view over the two wrist views on a 384x320 canvas; dual-arm joint actions; replan 24.
    "paper-robotwin": _paper(
        "paper-robotwin",
        (
            ViewLayout("front", 192, 320, 0, 0),
            ViewLayout("left_wrist", 192, 160, 192, 0),
            ViewLayout("right_wrist", 192, 160, 192, 160),
        ),
        action_dim=14,
        state_dim=14,
        action_layers=16,
        temporal=TemporalConfig(replan_steps=24),
        training=TrainingConfig(global_batch_size=320, epochs=5, steps=94_925),
    ),
    # Real robot (AgileX dual arm): one frontal 256x320 view.
    "paper-real": _paper(
        "paper-real",
        (ViewLayout("front", 256, 320),),
        action_dim=14,
        state_dim=14,
        training=TrainingConfig(steps=40_800),
    ),
    # CPU size: every mechanism of the paper (text injection, multi-level taps every quarter of the depth, RoPE,
    # concatenation conditioning, the same transformers/diffusers classes), two 64x64 views.
    "tiny": EnfoldConfig(
        name="tiny",
        views=(ViewLayout("scene", 64, 64, 0, 0), ViewLayout("gripper", 64, 64, 0, 64)),
        encoder=EncoderConfig(
            hidden_size=64,
            num_layers=4,
            num_heads=4,
            intermediate_size=128,
            num_register_tokens=4,
            patch_size=8,
            text_insert_layer=1,
            tap_layers=(0, 1, 2, 3),
        ),
        text=TextConfig(),
        generator=GeneratorConfig(
            num_layers=4,
            num_heads=2,
            head_dim=32,
            text_embed_dim=64,
            adaln_lora_dim=16,
            tap_layers=(0, 1, 2, 3),
            max_size=(16, 64, 64),
            sampling_steps=10,
        ),
        vae=VAEConfig(base_dim=8, z_dim=8, num_res_blocks=1),  # 0.65M: trained from nothing in minutes on a CPU
        prediction_head=PredictionHeadConfig(num_layers=2, hidden_size=64, num_heads=4, time_embed_dim=64),
        # The action head reads sg(z) and nothing else trains it: 4 x 128 (2 x 64 before) is the measured lever of
        # the embedded benchmark (+12 points for Enfold, +7 for action-only at 1500 steps; README, "The recipe").
        # z_merge 2: the 128 patch tokens enter as 32 (2 x 2 concatenated), the head's cost fell by half, success
        # unchanged (measured 38% vs 38%).
        action_head=ActionHeadConfig(
            num_layers=4,
            hidden_size=128,
            num_heads=4,
            time_embed_dim=64,
            action_dim=4,
            state_dim=4,
            z_merge=2,
            # Chunks from the mean path (no initial noise): measured on the same three exports of each policy,
            # Enfold 44.0% -> 47.7%, action-only 41.0% -> 50.7% (10 demonstrations per task leave the flow's
            # samples too spread to place a gripper on a 2 px target).
            noise_scale=0.0,
            # From the mean path the flow is nearly straight: 3 Euler steps, not 10, on the same six exports of
            # three demos, Enfold 53.3% -> 53.0%, action-only 55.0% -> 55.7% (1 and 5 steps tie too); a chunk costs
            # half the time (README, "The demo's numbers").
            sampling_steps=3,
        ),
        # The paper's future clip is 32 frames at LIBERO's 20 Hz, 1.6 s; MetaWorld steps at 80 Hz, so the same time is
        # 128 frames: at stride 16 the generator still sees 1 + 8 frames (measured +4 points for Enfold). Chunks of 16
        # actions, 8 executed (0.2 s / 0.1 s at 80 Hz; 32 / 10 before): measured +5 for Enfold, +2 for action-only.
        temporal=TemporalConfig(action_horizon=16, video_future_frames=128, video_stride=16, replan_steps=8),
        # 4 flow draws per window in the action loss (about 5% of a step): over three training seeds Enfold 47.7% ->
        # 51.3%, action-only 50.7% -> 52.0% (README, "The recipe", K4); the head sees 4x the (t, noise) pairs.
        loss=LossConfig(action_samples=4),
        training=TrainingConfig(global_batch_size=8, epochs=1, steps=2000, precision="fp32"),
    ),
}


def apply_overrides(config: EnfoldConfig, assignments: Iterable[str]) -> EnfoldConfig:
    """`config` with `dotted.key=value` assignments applied, e.g. "encoder.stem=conv", "action_head.num_layers=4",
    "encoder.stem_channels=[16,32,64]", "vae.pretrained=null". Values are JSON (a bare word is a string); each is
    checked against its field's type, and an unknown key is an error that lists the nearest names. The whole
    config is validated once, after the last assignment, so fields that must change together (vae.dim_mult with
    vae.temporal_downsample) can be set one after the other."""
    fields = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    for assignment in assignments:
        key, sep, raw = assignment.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"override {assignment!r} is not of the form dotted.key=value")
        path = key.strip().split(".")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        name = path[0]
        fields[name] = _new_field(EnfoldConfig, name, fields.get(name), path[1:], value, key.strip())
    return dataclasses.replace(config, **fields)  # the one validation


def _check_key(cls: type, name: str, key: str) -> None:
    if name not in get_type_hints(cls) or name == "views":
        known = [k for k in _dotted_keys(EnfoldConfig) if k != "views"]
        near = difflib.get_close_matches(key, known, n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(near)}?" if near else f"; known keys: {', '.join(known)}"
        raise ValueError(f"unknown config key {key!r}{hint}")


def _new_field(owner: type, name: str, current: Any, rest: list[str], value: Any, key: str) -> Any:
    """The value field `name` of an `owner` section takes when `key` (its dotted path, `rest` below it) is set."""
    _check_key(owner, name, key)
    if not rest:
        return _typed(value, get_type_hints(owner)[name], key)
    if not dataclasses.is_dataclass(current):
        raise ValueError(f"config key {key!r}: {name!r} is a {type(current).__name__}, not a section")
    child = _new_field(type(current), rest[0], getattr(current, rest[0], None), rest[1:], value, key)  # checked there
    return dataclasses.replace(current, **{rest[0]: child})


def _typed(value: Any, hint: Any, key: str) -> Any:
    """`value` as a `hint` (int, float, str, bool, tuple[int, ...], X | None), or a ValueError naming `key`."""
    options = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    for option in options:
        if option is type(None) and value is None:
            return None
        if option is bool and isinstance(value, bool):
            return value
        if option is int and isinstance(value, int) and not isinstance(value, bool):
            return value
        if option is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if option is str and isinstance(value, str):
            return value
        if typing.get_origin(option) is tuple and isinstance(value, (list, tuple)):
            item = typing.get_args(option)[0]
            return tuple(_typed(v, item, key) for v in value)
    raise ValueError(f"config key {key!r} takes {_type_name(hint)}, got {value!r}")


def _type_name(hint: Any) -> str:
    plain = typing.get_origin(hint) is None and hasattr(hint, "__name__")
    return hint.__name__ if plain else str(hint).replace("typing.", "")


def _dotted_keys(cls: type, prefix: str = "") -> list[str]:
    keys = []
    for f in dataclasses.fields(cls):
        kind = _NESTED.get((cls.__name__, f.name))
        if kind is not None and kind is not ViewLayout:
            keys += _dotted_keys(kind, f"{prefix}{f.name}.")
        else:
            keys.append(prefix + f.name)
    return keys


def resolve_config(
    preset: str | None = None,
    config_file: str | Path | None = None,
    overrides: Iterable[str] = (),
    *,
    encoder_weights: str | None = None,
    generator_weights: str | None = None,
    vae: str | None = None,
    text_encoder: str | None = None,
) -> EnfoldConfig:
    """The config a command runs with: a config file (`enfold config init`) or a named preset (default "tiny"), then
    the pretrained-weights flags (encoder.pretrained, generator.pretrained, vae.pretrained, text.source), then the
    `dotted.key=value` overrides."""
    if preset is not None and config_file is not None:
        raise ValueError("give --preset or --config, not both (a config file already holds a whole model)")
    config = EnfoldConfig.load(config_file) if config_file is not None else get_preset(preset or "tiny")
    weights = {
        "encoder": ("pretrained", encoder_weights),
        "generator": ("pretrained", generator_weights),
        "vae": ("pretrained", vae),
        "text": ("source", text_encoder),
    }
    for section, (field_name, path) in weights.items():
        if path is not None:
            config = config.replace(**{section: dataclasses.replace(getattr(config, section), **{field_name: path})})
    return apply_overrides(config, overrides)


def get_preset(name: str) -> EnfoldConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None
