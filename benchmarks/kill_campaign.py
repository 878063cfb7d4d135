"""A kill -9 campaign over `enfold train`, `enfold collect` and `enfold eval`: each is killed with SIGKILL at seeded
random moments, run again (training with --resume once it has a checkpoint), and checked against an uninterrupted run.

    python benchmarks/kill_campaign.py [--train-kills 20] [--collect-kills 3] [--eval-kills 3] [--seed 0]

It first collects its own tiny MetaWorld dataset (`enfold collect`), builds the latent and text caches (`enfold
cache`), and runs each command once uninterrupted: that run's timings place the kills (spread over start-up and data
loading, the steps, logging and checkpoint writes) and its outputs are the reference. Checked after every kill:

- training: every complete checkpoint loads (weights, optimizer, state) and its weights equal the reference run's at
  the same step (<= --tolerance); metrics.jsonl, run_config.json and control/ parse or load; a finished run's weights
  equal the uninterrupted run's. A finished run is started afresh, so every kill lands in a run that resumes.
- collection: the dataset directory is absent (only `<dataset>.incomplete`, never read) or complete and equal to the
  reference (data, metadata, decoded frames); the rerun is not blocked by the dead holder's lock.
- evaluation: results.json is absent or whole; the episodes finished before a kill are kept (the same lines) by the
  rerun, which runs only the rest; the final outcomes equal the reference's.

Prints one table: kills, resumes, mismatches, corrupt files (the aim: 0 and 0), partial directories left (never read).
Everything runs on this machine's CPU, one thread per process, under --workdir (default: a temporary directory).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "TQDM_DISABLE": "1", "TOKENIZERS_PARALLELISM": "0"}
LOCKED = "is in use by pid"


def enfold(*args: str) -> list[str]:
    return [sys.executable, "-m", "enfold.cli", *args]


class Log:
    def __init__(self, path: Path) -> None:
        self.file = open(path, "a")  # noqa: SIM115 (the campaign's log, open throughout)

    def run(self, command: list[str], kill_after: float | None = None, watch=None) -> tuple[int | None, float]:
        """Run `command`; SIGKILL it after `kill_after` seconds if still running (returns None then) and its wall."""
        self.file.write(f"\n$ {' '.join(command)}  (kill after {kill_after})\n")
        self.file.flush()
        started = time.perf_counter()
        process = subprocess.Popen(command, stdout=self.file, stderr=subprocess.STDOUT, env=ENV)
        if watch is not None:
            watch(process, started)
        try:
            code = process.wait(timeout=kill_after)
        except subprocess.TimeoutExpired:
            process.send_signal(signal.SIGKILL)
            process.wait()
            code = None
        wall = time.perf_counter() - started
        self.file.write(f"-> {'SIGKILL' if code is None else f'exit {code}'} after {wall:.1f} s\n")
        self.file.flush()
        return code, wall

    def tail(self) -> str:
        self.file.flush()
        return Path(self.file.name).read_text()[-2000:]


def must(code: int | None, log: Log, what: str) -> None:
    if code != 0:
        raise SystemExit(f"{what} failed (exit {code}); the log's end:\n{log.tail()}")


class Tally:
    def __init__(self, name: str) -> None:
        self.name = name
        self.kills = self.resumes = self.completed = self.mismatches = self.corrupt = self.partials = 0
        self.blocked = 0  # reruns refused by a dead holder's lock
        self.notes: list[str] = []
        self.wall = 0.0

    def problem(self, kind: str, message: str) -> None:
        setattr(self, kind, getattr(self, kind) + 1)
        self.notes.append(f"{self.name}: {kind}: {message}")


# --- training -----------------------------------------------------------------------------------------------------


def checkpoint_steps(run: Path) -> list[int]:
    root = run / "checkpoints"
    if not root.is_dir():
        return []
    return sorted(int(p.name[5:]) for p in root.iterdir() if p.name.startswith("step-") and p.name[5:].isdigit())


def weights(path: Path) -> dict:
    from safetensors.torch import load_file

    return load_file(path / "model.safetensors")


def max_difference(a: dict, b: dict) -> float:
    if a.keys() != b.keys():
        return float("inf")
    return max(float((a[k].float() - b[k].float()).abs().max()) for k in a)


def inspect_run(run: Path, reference: Path, tally: Tally, tolerance: float, seen: dict) -> None:
    """Every complete checkpoint loads and equals the reference's at its step; the run's other files parse."""
    import torch

    for step in checkpoint_steps(run):
        path = run / "checkpoints" / f"step-{step:06d}"
        try:
            state = json.loads((path / "training_state" / "state.json").read_text())
            torch.load(path / "training_state" / "optimizer.pt", weights_only=True)
            torch.load(path / "training_state" / "scheduler.pt", weights_only=True)
            json.loads((path / "config.json").read_text())
            got = weights(path)
        except Exception as err:
            tally.problem("corrupt", f"{path}: {type(err).__name__}: {err}")
            continue
        if state["step"] != step:
            tally.problem("corrupt", f"{path}: state.json says step {state['step']}")
        key = (path, (path / "model.safetensors").stat().st_mtime_ns)
        if key in seen:
            continue  # checked after an earlier kill, unchanged since
        seen[key] = True
        difference = max_difference(got, weights(reference / "checkpoints" / f"step-{step:06d}"))
        if difference > tolerance:
            tally.problem("mismatches", f"{path}: weights differ from the uninterrupted run's by {difference:.3g}")
    metrics = run / "metrics.jsonl"
    if metrics.exists():
        lines = metrics.read_text().split("\n")
        for number, line in enumerate(lines[:-1]):
            try:
                json.loads(line)
            except ValueError:
                tally.problem("corrupt", f"{metrics} line {number + 1} does not parse")
    for name in ("run_config.json", "control/config.json"):
        if (run / name).exists():
            try:
                json.loads((run / name).read_text())
            except ValueError as err:
                tally.problem("corrupt", f"{run / name}: {err}")
    if (run / "control").exists():
        try:
            weights(run / "control")
        except Exception as err:
            tally.problem("corrupt", f"{run / 'control'}: {type(err).__name__}: {err}")
    partials = list((run / "checkpoints").glob("*.incomplete")) if (run / "checkpoints").is_dir() else []
    tally.partials += len(partials) + (run / "control.incomplete").exists()


def watch_for(ready):
    """A watcher (run in a thread) recording when `ready()` first holds: the end of a phase of the reference run."""
    import threading

    found = {}

    def watch(process, started):
        while process.poll() is None:
            if ready():
                found["at"] = time.perf_counter() - started
                return
            time.sleep(0.05)

    return found, lambda p, s: threading.Thread(target=watch, args=(p, s), daemon=True).start()


def train_campaign(args, work: Path, log: Log, dataset: Path, cache: Path, rng: random.Random) -> Tally:
    tally = Tally("train")
    started = time.perf_counter()
    common = ["--dataset", str(dataset), "--steps", str(args.steps), "--batch-size", "4", "--save-every", "2"]
    common += ["--log-every", "1", "--warmup-steps", "2", "--keep-last", "1000", "--learning-rate", "1e-3"]
    common += ["--latent-cache", str(cache / "latents"), "--text-cache", str(cache / "text")]
    common += ["--frame-cache", str(work / "frames"), "--vae", str(work / "vae")]
    reference = work / "train-reference"
    metrics = reference / "metrics.jsonl"
    found, watch = watch_for(lambda: metrics.exists() and metrics.stat().st_size > 0)
    code, total = log.run(enfold("train", *common, "--output", str(reference)), watch=watch)
    must(code, log, "the uninterrupted training run")
    startup = found.get("at", total * 0.5)
    per_step = (total - startup) / args.steps
    print(f"train reference: {total:.1f} s ({startup:.1f} s to the first step, {per_step:.2f} s/step)", flush=True)
    run, seen = work / "train-killed", {}
    while tally.kills < args.train_kills:
        done = max(checkpoint_steps(run), default=0)
        resume = ["--resume"] if done else []
        tally.resumes += bool(resume)
        # a moment from half the start-up to the end of the steps this invocation has left
        delay = rng.uniform(0.5 * startup, startup + (args.steps - done) * per_step)
        code, _ = log.run(enfold("train", *common, "--output", str(run), *resume), kill_after=delay)
        if code is None:
            tally.kills += 1
        elif code == 2 and LOCKED in log.tail():
            tally.problem("blocked", "a rerun was refused by the killed run's lock")
        elif code != 0:
            tally.problem("corrupt", f"a rerun failed (exit {code}): {log.tail()[-300:]}")
        inspect_run(run, reference, tally, args.tolerance, seen)
        if code == 0:  # it finished before the kill: compare, then start a fresh run for the remaining kills
            tally.completed += 1
            final = max_difference(weights(run / "control"), weights(reference / "control"))
            if final > args.tolerance:
                tally.problem("mismatches", f"finished run's control export differs by {final:.3g}")
            shutil.rmtree(run)
            seen = {}
    resume = ["--resume"] if checkpoint_steps(run) else []
    tally.resumes += bool(resume)
    code, _ = log.run(enfold("train", *common, "--output", str(run), *resume))
    must(code, log, "the last (resumed) training run")
    inspect_run(run, reference, tally, args.tolerance, seen)
    tally.completed += 1
    final = max_difference(
        weights(run / f"checkpoints/step-{args.steps:06d}"), weights(reference / f"checkpoints/step-{args.steps:06d}")
    )
    if final > args.tolerance:
        tally.problem("mismatches", f"the resumed run's final weights differ by {final:.3g}")
    print(f"train: final weights differ from the uninterrupted run's by {final:.3g}", flush=True)
    tally.wall = time.perf_counter() - started
    return tally


# --- collection -----------------------------------------------------------------------------------------------------


def same_dataset(a: Path, b: Path) -> str | None:
    """None if the datasets hold the same data, metadata and frames; else what differs."""
    import numpy as np
    import pyarrow.parquet as pq

    from enfold.data.lerobot import LeRobotDataset

    try:
        x, y = LeRobotDataset(a), LeRobotDataset(b)
    except Exception as err:
        return f"{type(err).__name__}: {err}"
    if x.num_episodes != y.num_episodes or x.num_frames != y.num_frames:
        return f"{x.num_episodes}/{x.num_frames} episodes/frames vs {y.num_episodes}/{y.num_frames}"
    for path in sorted((a / "data").rglob("*.parquet")):
        if not pq.read_table(path).equals(pq.read_table(b / path.relative_to(a))):
            return f"{path.relative_to(a)} differs"
    for key in x.camera_keys:
        for episode in (x.episodes[0], x.episodes[-1]):
            frames = range(episode.length)
            if not np.array_equal(
                x.camera_frames(key, episode.index, frames), y.camera_frames(key, episode.index, frames)
            ):
                return f"{key} frames of episode {episode.index} differ"
    return None


def collect_campaign(args, work: Path, log: Log, collect: list[str], reference: Path, timing, rng) -> Tally:
    tally = Tally("collect")
    started = time.perf_counter()
    output = work / "collect-killed"
    wall, writing = timing  # the reference's wall time, and when it began writing the dataset
    for number in range(args.collect_kills):
        # alternately during the rollouts (before the first episode is written) and while the dataset is written
        delay = rng.uniform(0.3 * writing, writing) if number % 2 else rng.uniform(writing, wall)
        code, _ = log.run(enfold("collect", *collect, "--output", str(output)), kill_after=delay)
        if code is None:
            tally.kills += 1
        elif code == 2 and LOCKED in log.tail():
            tally.problem("blocked", "a rerun was refused by the killed run's lock")
        if output.exists():  # the kill came after the rename (or no kill): it must be the whole dataset
            difference = same_dataset(output, reference)
            if difference:
                tally.problem("mismatches" if "differ" in difference else "corrupt", f"{output}: {difference}")
            tally.completed += 1
            shutil.rmtree(output)
        partial = output.with_name(output.name + ".incomplete")
        if partial.exists():
            tally.partials += 1
            tally.resumes += 1  # the next run starts over the leftover
    code, _ = log.run(enfold("collect", *collect, "--output", str(output)))
    must(code, log, "the last collection run")
    difference = same_dataset(output, reference)
    if difference:
        tally.problem("mismatches", f"{output}: {difference}")
    tally.completed += 1
    tally.wall = time.perf_counter() - started
    return tally


# --- evaluation ---------------------------------------------------------------------------------------------------


def episode_lines(output: Path) -> list[str]:
    path = output / "episodes.jsonl"
    if not path.exists():
        return []
    lines = path.read_text().split("\n")
    return lines[1:-1]  # after the header; the last piece is "" or a line being written


def outcomes(output: Path) -> dict:
    data = json.loads((output / "results.json").read_text())
    return {
        (e["task"], e["index"]): (e["seed"], e["success"], e["length"], e["action_digest"]) for e in data["episodes"]
    }


def eval_campaign(args, work: Path, log: Log, evaluate: list[str], reference: Path, timing, rng) -> Tally:
    tally = Tally("eval")
    started = time.perf_counter()
    output = work / "eval-killed"
    wall, first = timing  # the reference's wall time, and when its first episode began (its log was opened)
    kept: list[str] = []
    for _ in range(args.eval_kills):
        # a moment among the episodes a rerun still has to run (a rerun starts up, then runs the rest)
        left = (wall - first) * (1 - len(kept) / args.episodes)
        code, _ = log.run(enfold("eval", *evaluate, "--output", str(output)), kill_after=first + rng.uniform(0, left))
        tally.kills += code is None
        if code == 2 and LOCKED in log.tail():
            tally.problem("blocked", "a rerun was refused by the killed run's lock")
        lines = episode_lines(output)
        if lines[: len(kept)] != kept:
            tally.problem("mismatches", "episodes finished before a kill were lost or re-run")
        tally.resumes += bool(kept)
        for number, line in enumerate(lines):
            try:
                json.loads(line)
            except ValueError:
                tally.problem("corrupt", f"episodes.jsonl line {number + 2} does not parse")
        if (output / "results.json").exists():
            try:
                got = outcomes(output)
            except Exception as err:
                tally.problem("corrupt", f"results.json: {type(err).__name__}: {err}")
            else:
                tally.completed += 1
                if got != outcomes(reference):
                    tally.problem("mismatches", "a finished evaluation's outcomes differ from the reference's")
            shutil.rmtree(output)
            lines = []
        kept = lines
    tally.resumes += bool(kept)
    code, _ = log.run(enfold("eval", *evaluate, "--output", str(output)))
    must(code, log, "the last evaluation run")
    if episode_lines(output)[: len(kept)] != kept:
        tally.problem("mismatches", "episodes finished before the last kill were lost or re-run")
    resumed = json.loads((output / "results.json").read_text())["settings"]["resumed_episodes"]
    if resumed != len(kept):
        tally.problem("mismatches", f"the last run resumed {resumed} episodes, {len(kept)} were finished")
    if outcomes(output) != outcomes(reference):
        tally.problem("mismatches", "the resumed evaluation's outcomes differ from the reference's")
    tally.completed += 1
    tally.notes.append(f"eval: the last run resumed {resumed} finished episodes of {len(outcomes(output))}")
    tally.wall = time.perf_counter() - started
    return tally


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--train-kills", type=int, default=20)
    parser.add_argument("--collect-kills", type=int, default=3)
    parser.add_argument("--eval-kills", type=int, default=3)
    parser.add_argument("--steps", type=int, default=12, help="training steps (batch 4, a checkpoint every 2)")
    parser.add_argument("--episodes", type=int, default=4, help="evaluation episodes (reach-v3, 30 steps each)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the kill moments")
    parser.add_argument("--tolerance", type=float, default=1e-6, help="largest weight difference allowed")
    parser.add_argument("--workdir", help="where to work (default: a temporary directory, removed at the end)")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    temporary = args.workdir is None
    work = Path(args.workdir or tempfile.mkdtemp(prefix="kill-campaign-"))
    work.mkdir(parents=True, exist_ok=True)
    if any(work.iterdir()) and not temporary:
        raise SystemExit(f"--workdir {work} is not empty: the campaign needs a fresh directory")
    log = Log(work / "campaign.log")
    began = time.perf_counter()
    try:
        dataset = work / "dataset"
        collect = ["--tasks", "reach-v3", "--demos-per-task", "2", "--max-steps", "150", "--workers", "1"]
        partial = work / "dataset.incomplete"
        found, watch = watch_for(partial.exists)
        code, collect_wall = log.run(enfold("collect", *collect, "--output", str(dataset)), watch=watch)
        must(code, log, "the reference collection")
        collect_timing = collect_wall, found.get("at", 0.5 * collect_wall)
        vae = work / "vae"  # a VAE of its own (a few steps): the latent cache holds its latents
        if not vae.exists():
            code, _ = log.run(enfold("train-vae", "--dataset", str(dataset), "--output", str(vae), "--image-steps", "2",
                                     "--steps", "0", "--image-batch-size", "2"))  # fmt: skip
            must(code, log, "enfold train-vae")
        if not (work / "cache" / "latents").exists():
            code, _ = log.run(
                enfold("cache", "--dataset", str(dataset), "--output", str(work / "cache"), "--vae", str(vae))
            )
            must(code, log, "enfold cache")
        print(f"collect reference: {collect_wall:.1f} s ({collect_timing[1]:.1f} s to the first write)", flush=True)
        print(f"setup: dataset and caches in {time.perf_counter() - began:.0f} s", flush=True)
        tallies = [train_campaign(args, work, log, dataset, work / "cache", rng)] if args.train_kills else []
        if args.collect_kills:
            tallies.append(collect_campaign(args, work, log, collect, dataset, collect_timing, rng))
        if args.eval_kills:
            evaluate = ["--checkpoint", str(work / "train-reference"), "--tasks", "reach-v3"]
            evaluate += ["--episodes-per-task", str(args.episodes), "--max-steps", "30", "--workers", "0"]
            evaluate += ["--videos", "1", "--no-progress"]
            reference = work / "eval-reference"
            if not (work / "train-reference" / "control").exists():
                raise SystemExit("the evaluation needs the training reference run (do not pass --train-kills 0)")
            found, watch = watch_for((reference / "episodes.jsonl").exists)
            code, eval_wall = log.run(enfold("eval", *evaluate, "--output", str(reference)), watch=watch)
            must(code, log, "the uninterrupted evaluation")
            eval_timing = eval_wall, found.get("at", 0.5 * eval_wall)
            print(f"eval reference: {eval_wall:.1f} s ({eval_timing[1]:.1f} s to the first episode)", flush=True)
            tallies.append(eval_campaign(args, work, log, evaluate, reference, eval_timing, rng))
    finally:
        log.file.close()
    print(f"\nkill campaign, seed {args.seed}: {platform.machine()} {platform.system()}, {os.cpu_count()} CPUs, "
          f"1 thread per process, {time.perf_counter() - began:.0f} s in all")  # fmt: skip
    header = ("command", "kills", "resumes", "runs finished", "mismatches", "corrupt files", "blocked by lock",
              "partials left (never read)", "wall s")  # fmt: skip
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for t in tallies:
        row = (t.name, t.kills, t.resumes, t.completed, t.mismatches, t.corrupt, t.blocked, t.partials, f"{t.wall:.0f}")
        print("| " + " | ".join(map(str, row)) + " |")
    for t in tallies:
        for note in t.notes:
            print(note)
    if temporary:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if all(t.mismatches == t.corrupt == t.blocked == 0 for t in tallies) else 1


if __name__ == "__main__":
    sys.exit(main())
