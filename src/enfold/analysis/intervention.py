"""Re-imagining after an intervention (the paper's human-intervention figure), in the embedded MetaWorld benchmark.

The policy (encoder + action head, replanning every `replan_steps`) runs an episode; at step `at_step` the task's
object is displaced in the simulator (`MetaWorldEnv.move_object`), the instruction unchanged. The generator imagines
the future from the observation just before the move and from the one just after (the updated representation z+),
and the policy then continues from the moved scene. The figure puts the two imagined futures next to what the
policy executed, at the clip's stride. The generator is used only to visualise; actions come from the representation.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw
from tqdm.auto import tqdm

from ..data.stats import Normalizer
from ..policy import NORM_STATS_NAME, ControlPolicy, read_env_config
from ..processor import compose_canvas
from . import metrics
from .common import AnalysisError, clip_span, load_model, save_json

ROWS = ("imagined before the move", "imagined after the move", "executed after the move")


def _env_config(checkpoint: Path):
    from ..envs.metaworld import MetaWorldConfig

    for place in (checkpoint, checkpoint.parent.parent / "control"):
        record = read_env_config(place)
        if record is not None:
            return MetaWorldConfig.from_dict(record["config"])
    return MetaWorldConfig()


def _canvas(views: dict[str, np.ndarray], config) -> np.ndarray:
    """(H, W, 3) uint8 canvas of the observation's views, laid out as the preset tiles them."""
    tensors = {k: torch.from_numpy(np.ascontiguousarray(v)).permute(2, 0, 1) for k, v in views.items()}
    return compose_canvas(tensors, config.views).permute(1, 2, 0).numpy()


@torch.no_grad()
def intervene(
    checkpoint: str | Path,
    output_dir: str | Path,
    task: str = "push-v3",
    seed: int = 1_000_000,
    at_step: int = 20,
    offset: Sequence[float] = (0.1, 0.0),
    sampling_steps: int | None = None,
    progress: bool = True,
) -> dict:
    """Run the intervention episode; write intervention.png, intervention.gif and intervention.json."""
    from ..envs.metaworld import MetaWorldEnv

    model, checkpoint = load_model(checkpoint, ("generator", "vae"), "intervention re-imagining")
    cfg = model.config
    if not (checkpoint / NORM_STATS_NAME).is_file():
        raise AnalysisError(f"{checkpoint} lacks {NORM_STATS_NAME}: the policy needs the training normalization")
    policy = ControlPolicy(model, Normalizer.load(checkpoint / NORM_STATS_NAME), str(checkpoint), seed=seed)
    future, stride = clip_span(cfg)
    steps_after = future * stride
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    env = MetaWorldEnv(task, _env_config(checkpoint))
    bar = tqdm(total=at_step + steps_after, desc=f"intervention {task}", unit="step", disable=not progress)
    try:
        obs = env.reset(seed)
        chunk, used, success_before = None, 0, False

        def act(observation) -> np.ndarray:
            nonlocal chunk, used
            if chunk is None or used >= cfg.temporal.replan_steps:
                chunk = policy.infer({**observation, "instruction": env.instruction})
                used = 0
            used += 1
            return chunk[used - 1]

        for _ in range(at_step):
            obs, _, _, _, info = env.step(act(obs))
            success_before |= info["success"]
            bar.update(1)
        before = obs
        object_before = before["raw"][4:7].tolist()
        after = env.move_object(np.asarray(offset, np.float64))
        object_after = after["raw"][4:7].tolist()
        chunk = None  # the policy replans at once from the moved scene
        executed, obs, success_after = [_canvas(after["views"], cfg)], after, False
        for step in range(1, steps_after + 1):
            obs, _, _, _, info = env.step(act(obs))
            success_after |= info["success"]
            if step % stride == 0:
                executed.append(_canvas(obs["views"], cfg))
            bar.update(1)
    finally:
        bar.close()
        env.close()

    imagined = {}
    for name, observation in (("before", before), ("after", after)):
        generator = torch.Generator().manual_seed(seed)  # the same noise before and after
        video = model.imagine({"views": observation["views"]}, env.instruction, sampling_steps, generator)
        imagined[name] = (video[0].transpose(0, 1).clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1).numpy()
    executed_clip = np.stack(executed)
    scale = 1 / 255.0
    record = {
        "checkpoint": str(checkpoint),
        "task": task,
        "instruction": env.instruction,
        "seed": seed,
        "at_step": at_step,
        "offset_m": list(map(float, offset)),
        "object_before": object_before,
        "object_after": object_after,
        "success_before_move": bool(success_before),
        "success_after_move": bool(success_after),
        "steps_after": steps_after,
        "sampling_steps": sampling_steps or cfg.generator.sampling_steps,
        # how far the imagined future moved with the scene, and how close each is to what the policy then did
        "imagined_change_l1": float(np.abs(imagined["after"][1:] * scale - imagined["before"][1:] * scale).mean()),
        "psnr_imagined_after_vs_executed": metrics.psnr(imagined["after"][1:] * scale, executed_clip[1:] * scale),
        "psnr_imagined_before_vs_executed": metrics.psnr(imagined["before"][1:] * scale, executed_clip[1:] * scale),
    }
    rows = [imagined["before"], imagined["after"], executed_clip]
    _figure(rows, record).save(output_dir / "intervention.png")
    pictures = [Image.fromarray(np.concatenate([r[k] for r in rows], axis=1)) for k in range(len(executed_clip))]
    pictures = [p.resize((p.width * 2, p.height * 2), Image.NEAREST) for p in pictures]
    pictures[0].save(output_dir / "intervention.gif", save_all=True, append_images=pictures[1:], duration=300, loop=0)
    record["figure"], record["gif"] = str(output_dir / "intervention.png"), str(output_dir / "intervention.gif")
    save_json(output_dir / "intervention.json", record)
    return record


def _figure(rows: list[np.ndarray], record: dict, scale: int = 2) -> Image.Image:
    t, h, w, _ = rows[0].shape
    h, w = h * scale, w * scale
    label_w, caption_h, gap = 150, 28, 2
    image = Image.new("RGB", (label_w + t * (w + gap), caption_h + len(rows) * (h + gap)), "white")
    draw = ImageDraw.Draw(image)
    draw.text(
        (2, 1),
        f"{record['instruction']}: object moved by {record['offset_m']} m at step {record['at_step']}",
        fill="black",
    )
    draw.text(
        (2, 14), "frame 0 = the observation (before / after the move), then the future at the clip stride", fill="black"
    )
    for r, (label, clip) in enumerate(zip(ROWS, rows, strict=True)):
        y = caption_h + r * (h + gap)
        draw.text((2, y + h // 2 - 5), label, fill="red" if r == 0 else "green" if r == 1 else "black")
        for k in range(t):
            image.paste(Image.fromarray(clip[k]).resize((w, h), Image.NEAREST), (label_w + k * (w + gap), y))
    return image
