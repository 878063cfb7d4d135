"""The `enfold` command: parses arguments and calls the library."""

from __future__ import annotations

import argparse
import json
import sys
import time

from .models.config import PRESETS, get_preset, resolve_config


def _info(args: argparse.Namespace) -> int:
    from .models.summary import format_counts, parameter_counts

    if args.config and args.preset:
        raise ValueError("give --preset or --config, not both")
    if args.config:
        configs = [(args.config, resolve_config(None, args.config, args.set or ()))]
    else:
        names = args.preset or list(PRESETS)
        configs = [(name, resolve_config(name, None, args.set or ())) for name in names]
    for name, config in configs:
        counts = parameter_counts(config)
        if args.json:
            print(json.dumps({"preset": name, "parameters": counts}))
        else:
            print(format_counts(config, counts))
    return 0


def _presets(args: argparse.Namespace) -> int:
    if args.name:
        print(json.dumps(get_preset(args.name).to_dict(), indent=2))
    else:
        for name in PRESETS:
            print(name)
    return 0


FIT_WORDS = {"crop": "frames centre-cropped to the view's aspect, then scaled", "resize": "frames scaled"}


def _config_init(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .data.dataset_config import config_for_dataset
    from .data.lerobot import LeRobotDataset

    output = Path(args.output)
    if output.exists() and not args.force:
        raise FileExistsError(f"{output} already exists; pass --force to overwrite it")
    dataset = LeRobotDataset(args.dataset)
    preset = resolve_config(args.preset, None, ())
    config = config_for_dataset(
        dataset, preset, cameras=args.cameras, state_key=args.state_key, action_key=args.action_key, name=args.name
    )
    from .models.config import apply_overrides

    config = apply_overrides(config, args.set or ())
    output.parent.mkdir(parents=True, exist_ok=True)
    config.save(output)
    views = ", ".join(f"{config.data.image_key(v.name)} -> view {v.name!r} {v.height}x{v.width}" for v in config.views)
    data = config.data
    print(
        f"wrote {output}: {views} ({FIT_WORDS[data.image_fit]}); state "
        f"{data.state_key!r} ({config.action_head.state_dim}), action {data.action_key!r} "
        f"({config.action_head.action_dim}), {data.fps} fps, instruction {data.instruction!r}; "
        f"train with --config {output}"
    )
    return 0


# Which `enfold convert` options each format takes (the others are refused rather than silently ignored).
CONVERT_OPTIONS = {
    "libero-hdf5": ("vcodec", "instruction_source"),
    "robotwin-hdf5": ("vcodec", "instruction", "seed", "tasks", "configs", "fps"),
    "lerobot-v2": ("vcodec", "reencode", "crf", "pix_fmt"),
}


def _convert(args: argparse.Namespace) -> int:
    allowed = CONVERT_OPTIONS[args.format]
    refused = [
        k for ks in CONVERT_OPTIONS.values() for k in ks if k not in allowed and getattr(args, k) not in (None, False)
    ]
    if refused:
        flags = ", ".join(sorted({"--" + k.replace("_", "-") for k in refused}))
        raise ValueError(f"{flags}: not an option of {args.format}")
    given = _given(args, *allowed)
    if args.format == "libero-hdf5":
        from .data.convert_libero import convert_libero_hdf5

        start = time.perf_counter()
        report = convert_libero_hdf5(args.source, args.destination, **given)
        print(
            f"wrote {args.destination}: {report.demos} episodes ({report.demos} demos from {report.files} files), "
            f"{report.frames_kept} frames, 2 cameras, {time.perf_counter() - start:.1f} s; removed "
            f"{report.noops_removed} no-op transitions, dropped {report.demos_dropped_empty} empty demos"
        )
        return 0
    if args.format == "robotwin-hdf5":
        from .data.convert_robotwin import convert_robotwin_hdf5

        print(convert_robotwin_hdf5(args.source, args.destination, **given).summary())
        return 0
    from .data.convert_lerobot_v2 import convert_lerobot_v2

    print(convert_lerobot_v2(args.source, args.destination, **given).summary())
    return 0


def task_counts(assignments: list[str], flag: str) -> dict[str, int]:
    """TASK=N words of a flag as {task: N}; a word of another form is an error naming it."""
    counts = {}
    for word in assignments:
        task, sep, number = word.partition("=")
        if not sep or not task or not number.strip().isdigit():
            raise ValueError(f"{flag} takes TASK=N words (e.g. push-v3=80), got {word!r}")
        counts[task] = int(number)
    return counts


def _given(args: argparse.Namespace, *names: str) -> dict:
    """The named options the user set (None: unset), so the library's defaults stay the only defaults."""
    return {name: getattr(args, name) for name in names if getattr(args, name) is not None}


def _main_process() -> bool:
    """Rank 0 of a torchrun/accelerate launch (or a plain run): the process that holds the run directory's lock."""
    import os

    return int(os.environ.get("RANK", "0")) == 0


def _collect(args: argparse.Namespace) -> int:
    from .envs.collect import collect_metaworld
    from .io import lock_output

    with lock_output(args.output):  # one writer per dataset (refused at once, naming the holder)
        report = collect_metaworld(
            args.output,
            demos_per_task=args.demos_per_task,
            tasks=args.tasks,
            task_demos=task_counts(args.task_demos, "--task-demos"),
            views=tuple(args.views),
            image_size=tuple(args.resolution),
            max_episode_steps=args.max_steps,
            seed=args.seed,
            workers=args.workers,
            vcodec=args.vcodec,
            actions=not args.no_actions,
            **_given(
                args,
                "crf",
                "pix_fmt",
                "render_scale",
                "action_repeat",
                "action_noise",
                "scene_lookat",
                "side_fovy",
                "side_lookat",
            ),
            **({} if args.scene_fovy is None else {"scene_fovy": args.scene_fovy or None}),
        )
    print(
        f"wrote {report.output}: {report.demos_kept} demos kept, {report.demos_dropped} dropped (failed), "
        f"{report.frames} frames, {report.wall_s:.0f} s"
    )
    return 0


def _train(args: argparse.Namespace) -> int:
    from .train.trainer import TrainConfig, train

    fields = {f for f in TrainConfig.__dataclass_fields__}
    given = {k: tuple(v) if isinstance(v, list) else v for k, v in vars(args).items() if k in fields and v is not None}
    for key in ("dataset", "latent_cache"):  # one dataset stays a plain path (as run_config.json records it)
        if isinstance(given.get(key), tuple) and len(given[key]) == 1:
            given[key] = given[key][0]
    config = TrainConfig(**given, overrides=tuple(args.set or ()))
    if _main_process():
        from .io import lock_directory

        with lock_directory(args.output):  # one writer per run directory (refused at once, naming the holder)
            result = train(config)
    else:
        result = train(config)
    if result.control is not None:  # the main process reports
        losses = ", ".join(
            f"{k} {result.first.get(k, float('nan')):.4f} -> {result.last.get(k, float('nan')):.4f}"
            for k in ("g2r", "r2g", "action")
        )
        if result.tail_from is not None:
            losses += f"; from step {result.tail_from + 1} the action head alone (training.head_tail)"
        print(
            f"trained {result.steps} steps in {result.wall_s:.0f} s, {result.passes:.1f} passes over {result.windows} "
            f"windows ({losses}); checkpoint {result.checkpoint}; "
            f"control export {result.control}"
        )
    return 0


def _cache(args: argparse.Namespace) -> int:
    from .data.lerobot import LeRobotDataset
    from .train.caches import build_caches

    config = resolve_config(args.preset, args.config, args.set or (), vae=args.vae, text_encoder=args.text_encoder)
    latents, text = build_caches(LeRobotDataset(args.dataset), config, args.output, batch_size=args.batch_size)
    print(f"latent cache {latents}; text cache {text}; train with --latent-cache {latents} --text-cache {text}")
    return 0


def _train_vae(args: argparse.Namespace) -> int:
    from .train.vae_stage import train_vae

    options = (
        "image_steps",
        "steps",
        "image_batch_size",
        "batch_size",
        "learning_rate",
        "kl_weight",
        "hard_pixel_weight",
        "hard_pixel_fraction",
    )
    given = {k: getattr(args, k) for k in options if getattr(args, k) is not None}  # else train_vae's defaults
    config = resolve_config(args.preset, args.config, args.set or ())
    report = train_vae(args.dataset, args.output, preset=config, seed=args.seed, num_workers=args.num_workers, **given)
    print(
        f"wrote {report.output}: PSNR {report.psnr_before:.1f} -> {report.psnr_after:.1f} dB on {report.eval_clips} "
        f"{report.eval_split} clips (their mean frame: {report.psnr_mean_frame:.1f} dB), {report.wall_seconds:.0f} s; "
        f"train with --vae {report.output}"
    )
    return 0


def _study(args: argparse.Namespace) -> int:
    from .study import run_study, study_plan

    plan = study_plan(
        args.study,
        args.budget,
        args.seeds,
        labelled_per_task=args.labelled_per_task,
        video_per_task=args.videos_per_task,
        video_ratio=args.video_ratio,
        head_steps=args.head_steps,
        train_steps=args.train_steps,
    )
    run_study(args.output, plan, parallel=args.parallel)
    return 0


def _demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    run_demo(
        args.output,
        args.budget,
        seed=args.seed,
        head_steps=args.head_steps,
        reproducible=args.reproducible,
        train_steps=args.train_steps,
        task_demos=task_counts(args.task_demos, "--task-demos"),
    )
    return 0


def _plot_run(args: argparse.Namespace) -> int:
    from .train.metrics import plot_run

    print(plot_run(args.run_dir, args.output))
    return 0


def _add_train_steps(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--train-steps",
        type=int,
        help="training steps for each policy instead of the budget's (its head tail stays the same share of them)",
    )


def _add_task_demos(parser: argparse.ArgumentParser, others: str) -> None:
    parser.add_argument(
        "--task-demos",
        nargs="+",
        default=[],
        metavar="TASK=N",
        help=f"another number of demonstrations for these tasks, e.g. push-v3=80 ({others})",
    )


def _add_head_steps(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--head-steps",
        type=int,
        help="then train a fresh action head this many steps over each policy's frozen encoder and evaluate that "
        "(the budget's own by default: none but smoke's; 0 turns it off)",
    )


def _add_set(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="change one field of the preset or config file, e.g. --set encoder.stem=conv --set "
        "action_head.num_layers=4 (JSON values; repeatable)",
    )


def _add_model_source(parser: argparse.ArgumentParser) -> None:
    """--preset NAME or --config FILE (default: the tiny preset), then --set."""
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--preset", choices=list(PRESETS), help="a named preset (default tiny)")
    source.add_argument("--config", metavar="FILE", help="a config file (enfold config init; enfold presets NAME)")
    _add_set(parser)


WEIGHT_FLAGS = {
    "encoder_weights": "a DINOv3ViTModel directory (transformers save_pretrained) for the encoder (encoder.pretrained)",
    "generator_weights": "a CosmosTransformer3DModel directory (diffusers; or a pipeline holding transformer/) for "
    "the generator (generator.pretrained)",
    "vae": "an AutoencoderKLWan directory (diffusers; or a pipeline holding vae/) for the frozen VAE (vae.pretrained)",
    "text_encoder": "a transformers or sentence-transformers text model directory (text.source)",
}


def _add_weights(parser: argparse.ArgumentParser, *names: str) -> None:
    for name in names:
        parser.add_argument("--" + name.replace("_", "-"), metavar="DIR", help=WEIGHT_FLAGS[name])


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="enfold", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    info = sub.add_parser("info", help="parameter counts per component (built on the meta device, no weights)")
    info.add_argument("--preset", nargs="+", choices=list(PRESETS), help="presets to count (default: all)")
    info.add_argument("--config", metavar="FILE", help="a config file instead (enfold config init)")
    info.add_argument("--json", action="store_true", help="one JSON line per preset")
    _add_set(info)
    info.set_defaults(func=_info)

    config = sub.add_parser("config", help="write a config file for a LeRobot dataset (then --config FILE)")
    config_sub = config.add_subparsers(dest="config_command", required=True)
    init = config_sub.add_parser(
        "init",
        help="a full config from a preset and a dataset: one view per camera, its state/action keys and sizes, fps, "
        "the instruction of a one-task dataset",
    )
    init.add_argument("--dataset", required=True, help="a LeRobot v3.0 dataset directory")
    init.add_argument("--preset", default="tiny", choices=list(PRESETS), help="sizes and recipe (default tiny)")
    init.add_argument("--output", required=True, help="the config file (JSON) to write")
    init.add_argument(
        "--cameras", nargs="+", metavar="KEY", help="camera features to use, in canvas order (default all)"
    )
    init.add_argument("--state-key", help="the state feature (default: observation.state, state, ...)")
    init.add_argument("--action-key", help="the action feature (default: action, actions)")
    init.add_argument("--name", help="the config's name (default PRESET-DATASETDIR)")
    init.add_argument("--force", action="store_true", help="overwrite an existing file")
    _add_set(init)
    init.set_defaults(func=_config_init)

    convert = sub.add_parser("convert", help="convert demonstrations to a LeRobot v3.0 dataset")
    convert.add_argument("format", choices=list(CONVERT_OPTIONS))
    convert.add_argument(
        "source",
        help="libero-hdf5: a LIBERO .hdf5 file or a directory of them; robotwin-hdf5: a folder holding "
        "{task}/{config}/data/episodeN.hdf5; lerobot-v2: a LeRobot v2.0/v2.1 dataset directory",
    )
    convert.add_argument("destination", help="the dataset directory to create")
    convert.add_argument("--vcodec", choices=["h264", "av1"], help="codec of encoded video (default h264)")
    convert.add_argument(
        "--instruction-source",
        choices=["file-name", "problem-info"],
        help="libero-hdf5: the task name's language, as the evaluation gives it (default), or problem_info's text",
    )
    convert.add_argument(
        "--instruction",
        choices=["seen", "unseen", "first"],
        help="robotwin-hdf5: a seeded draw from the episode's seen (default) or unseen instructions, or the first seen",
    )
    convert.add_argument("--seed", type=int, help="robotwin-hdf5: seed of the instruction draw (default 0)")
    convert.add_argument("--tasks", nargs="+", help="robotwin-hdf5: only these task folders (default: all)")
    convert.add_argument("--configs", nargs="+", help="robotwin-hdf5: only these config folders, e.g. demo_clean")
    convert.add_argument("--fps", type=int, help="robotwin-hdf5: the dataset's frame rate (default 17, ~250/15 Hz)")
    convert.add_argument(
        "--reencode",
        action="store_true",
        default=None,
        help="lerobot-v2: re-encode every camera (default: remux where the episodes' videos agree, else re-encode)",
    )
    convert.add_argument("--crf", type=int, help="lerobot-v2: quality of re-encoded video (default 30)")
    convert.add_argument("--pix-fmt", choices=["yuv420p", "yuv444p"], help="lerobot-v2: re-encoded chroma (yuv420p)")
    convert.set_defaults(func=_convert)

    collect = sub.add_parser("collect", help="scripted-expert demonstrations of a simulated benchmark, as LeRobot v3")
    collect.add_argument("--benchmark", default="metaworld-mt10", choices=["metaworld-mt10"])
    collect.add_argument("--output", required=True, help="the dataset directory to create")
    collect.add_argument("--demos-per-task", type=int, default=10)
    _add_task_demos(collect, "the others: --demos-per-task")
    collect.add_argument(
        "--tasks", nargs="+", help="MetaWorld v3 tasks (default: the ten of MT10; any of the 50 with a scripted expert)"
    )
    collect.add_argument(
        "--views",
        nargs="+",
        default=["scene", "gripper"],
        choices=["scene", "gripper", "side"],
        help="cameras to record (side: MetaWorld's 'corner', from the front left; default scene gripper)",
    )
    collect.add_argument("--resolution", nargs=2, type=int, default=[64, 64], metavar=("HEIGHT", "WIDTH"))
    collect.add_argument("--max-steps", type=int, default=300, help="episode step limit")
    collect.add_argument("--seed", type=int, default=0, help="offset of the collection seeds")
    collect.add_argument("--workers", type=int, default=2, help="rollout processes")
    collect.add_argument("--vcodec", default="h264", choices=["h264", "av1"])
    collect.add_argument("--crf", type=int, help="video quality (default 0: lossless H.264; LeRobot's is 30)")
    collect.add_argument("--pix-fmt", choices=["yuv444p", "yuv420p"], help="chroma subsampling (default yuv444p)")
    collect.add_argument(
        "--scene-fovy", type=float, help="scene camera's vertical field of view (default 40 degrees; 0: MetaWorld's 60)"
    )
    collect.add_argument(
        "--scene-lookat",
        nargs=3,
        type=float,
        metavar=("X", "Y", "Z"),
        help="turn the scene camera to face this world point, metres (default: MetaWorld's corner4 orientation)",
    )
    collect.add_argument("--side-fovy", type=float, help="the side camera's vertical field of view (default 45)")
    collect.add_argument(
        "--side-lookat", nargs=3, type=float, metavar=("X", "Y", "Z"), help="turn the side camera to face this point"
    )
    collect.add_argument("--render-scale", type=int, help="render k times larger and box-filter down (default 1)")
    collect.add_argument(
        "--action-repeat",
        type=int,
        help="hold each action for k simulator steps (default 1: 80 Hz); evaluation repeats as the data did",
    )
    collect.add_argument(
        "--action-noise",
        type=float,
        help="std of the noise added to the executed hand motion, the expert's action recorded (DART; default 0)",
    )
    collect.add_argument(
        "--no-actions", action="store_true", help="write video without the action feature (a pool for --video-dataset)"
    )
    collect.set_defaults(func=_collect)

    train = sub.add_parser("train", help="train Enfold on a LeRobot dataset (accelerate launch / torchrun for many)")
    train.add_argument(
        "--dataset",
        required=True,
        nargs="+",
        metavar="DIR",
        help="LeRobot v3.0 dataset(s); several train together under one config, their stats combined",
    )
    train.add_argument("--output", required=True, help="the run directory")
    train.add_argument(
        "--stage",
        default="joint",
        choices=["joint", "generator-warmup", "action-head"],
        help="joint training; the teacher's video-only warm-up before it; or a fresh action head alone over the "
        "frozen encoder of a joint run (--init-from), after it",
    )
    train.add_argument(
        "--variant",
        choices=["multi-level", "single-level", "future-pixels", "action-only", "video-only"],
        help="an ablation of the objective",
    )
    train.add_argument("--steps", type=int)
    train.add_argument("--batch-size", type=int, help="global batch size")
    train.add_argument("--grad-accum", type=int)
    train.add_argument("--learning-rate", type=float)
    train.add_argument("--weight-decay", type=float)
    train.add_argument("--warmup-steps", type=int)
    train.add_argument("--seed", type=int)
    train.add_argument("--save-every", type=int)
    train.add_argument("--keep-last", type=int)
    train.add_argument("--log-every", type=int)
    train.add_argument("--num-workers", type=int)
    train.add_argument("--precision", choices=["auto", "bf16", "fp32"])
    train.add_argument("--gradient-checkpointing", action="store_true", default=None)
    train.add_argument("--ema-decay", type=float)
    _add_weights(train, "encoder_weights", "generator_weights", "vae", "text_encoder")
    train.add_argument(
        "--init-from",
        help="an Enfold checkpoint: joint training starts its generator and VAE from it, --stage action-head its "
        "encoder (a checkpoint or a control export)",
    )
    train.add_argument(
        "--continue-head",
        action="store_true",
        default=None,
        help="--stage action-head: start from the --init-from run's own action head instead of a fresh one",
    )
    train.add_argument(
        "--latent-cache", nargs="+", metavar="DIR", help="latent cache directories (enfold cache), one per --dataset"
    )
    train.add_argument("--text-cache", help="a directory for instruction embeddings")
    train.add_argument("--frame-cache", help="a directory for decoded frames at the training resolution")
    train.add_argument(
        "--video-dataset",
        dest="video_datasets",
        nargs="+",
        action="extend",
        metavar="DIR",
        help="action-free video (LeRobot datasets; actions, if any, unread) mixed into each batch: G2R and R2G only",
    )
    train.add_argument(
        "--video-latent-cache",
        dest="video_latent_caches",
        nargs="+",
        action="extend",
        metavar="DIR",
        help="each video dataset's latent cache, in the same order (needed with --latent-cache)",
    )
    train.add_argument("--video-ratio", type=float, help="share of each batch from --video-dataset (default 0.5)")
    train.add_argument("--distributed", choices=["ddp", "fsdp"])
    train.add_argument("--resume", action="store_true", default=None)
    train.add_argument("--stop-after", type=int, help="end this invocation after N steps (continue with --resume)")
    train.add_argument("--wandb-project", help="log to Weights & Biases (off unless given)")
    _add_model_source(train)
    train.set_defaults(func=_train)

    cache = sub.add_parser("cache", help="precompute the frozen VAE's clip latents and the instruction embeddings")
    cache.add_argument("--dataset", required=True)
    cache.add_argument("--output", required=True, help="cache directory (latents/ and text/ inside)")
    _add_weights(cache, "vae", "text_encoder")
    cache.add_argument("--batch-size", type=int, default=16)
    _add_model_source(cache)
    cache.set_defaults(func=_cache)

    vae = sub.add_parser("train-vae", help="train the preset's video VAE on a dataset (for presets without one)")
    vae.add_argument("--dataset", required=True)
    vae.add_argument("--output", required=True, help="the VAE directory to create (diffusers format)")
    vae.add_argument("--image-steps", type=int, help="steps on single frames")
    vae.add_argument("--steps", type=int, help="steps on clips, after the image steps")
    vae.add_argument("--image-batch-size", type=int)
    vae.add_argument("--batch-size", type=int)
    vae.add_argument("--learning-rate", type=float)
    vae.add_argument("--kl-weight", type=float)
    vae.add_argument(
        "--hard-pixel-weight", type=float, help="weight of the error over each clip's worst pixels (default 0: none)"
    )
    vae.add_argument("--hard-pixel-fraction", type=float, help="the share of pixels that counts as worst (0.01)")
    vae.add_argument("--seed", type=int, default=0)
    vae.add_argument("--num-workers", type=int, default=0)
    _add_model_source(vae)
    vae.set_defaults(func=_train_vae)

    plot = sub.add_parser("plot-run", help="draw a run's loss curves to PNG")
    plot.add_argument("run_dir")
    plot.add_argument("--output", help="the PNG (default RUN_DIR/plots/losses.png)")
    plot.set_defaults(func=_plot_run)

    presets = sub.add_parser("presets", help="list presets, or print one as JSON")
    presets.add_argument("name", nargs="?")
    presets.set_defaults(func=_presets)

    demo = sub.add_parser("demo", help="the whole method on the embedded MetaWorld MT10 benchmark, on a CPU")
    demo.add_argument("--output", default="runs/demo", help="the demo directory (finished stages are reused)")
    demo.add_argument(
        "--budget", default="default", help="smoke, default (15-29 min, 2 cores), long (1-2 h), or a factor of default"
    )
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument(
        "--reproducible",
        action="store_true",
        help="keep Enfold's training on one thread after the action-only lane ends, so that a rerun on this machine "
        "exports the same weights, tensor for tensor (it otherwise takes two threads then, at a step that depends on "
        "timing)",
    )
    _add_train_steps(demo)
    _add_head_steps(demo)
    _add_task_demos(demo, "the others: the budget's number")
    demo.set_defaults(func=_demo)

    study = sub.add_parser(
        "study", help="the paper's supervision ablation (or the scarce-label study), seeds and intervals"
    )
    study.add_argument("--study", default="ablation", choices=["ablation", "recipe", "scarce-labels"])
    study.add_argument("--output", default="runs/study", help="the study directory (finished stages are reused)")
    study.add_argument("--budget", default="default", help="smoke, default, long, or a factor of default (as the demo)")
    study.add_argument("--seeds", type=int, help="training seeds per run (default 3; smoke 2)")
    _add_train_steps(study)
    _add_head_steps(study)
    study.add_argument(
        "--parallel", type=int, default=1, help="training runs side by side, one torch thread each (2 on 2 cores)"
    )
    scarce = "scarce-labels only: "
    study.add_argument(
        "--labelled-per-task",
        type=int,
        help="labelled demonstrations per task (scarce-labels: default 1; the others: the budget's)",
    )
    study.add_argument("--videos-per-task", type=int, help=scarce + "action-free videos per task (default 30)")
    study.add_argument("--video-ratio", type=float, help=scarce + "the videos' share of each batch (default 0.5)")
    study.set_defaults(func=_study)

    # the commands of the evaluation, serving, benchmark and analysis parts register their own flags
    from .analysis import commands as analyses
    from .bench import latency
    from .eval import closed_loop, compare, real_score
    from .serve import export, server

    for part in (closed_loop, compare, real_score, server, export, latency, analyses):
        part.add_command(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError, RuntimeError) as err:
        print(f"enfold {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
