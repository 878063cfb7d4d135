"""A soak of `enfold serve`: K clients over openpi's own client (openpi-client) for T minutes, on loopback only.

    python benchmarks/serve_soak.py [--clients 8] [--minutes 2] [--max-requests 100000]

A tiny random control export is served by `enfold serve` as a subprocess on 127.0.0.1 (one torch thread). Client 0
is hostile: it sends malformed requests (missing keys, wrong shapes and dtypes, through the openpi client) and raw
malformed frames (random bytes, text frames, truncated msgpack), and every tenth time a frame over the size limit
(the server closes that connection with 1009; it reconnects). Client 1 reconnects for every request. The others keep
one connection and send well-formed requests back to back. Bounded by --minutes and by --max-requests per client.

Reports per client: requests, answers, p50/p99 latency of the answered ones, errors by kind; the server's RSS at the
start and the end, and the size of its log. The aim: every well-formed request answered, no crash, RSS growth under
--rss-bound-mb, a log that the hostile client cannot grow without bound (the server's --log-rate).
"""

from __future__ import annotations

import argparse
import collections
import os
import platform
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

HOST = "127.0.0.1"  # loopback only, always


def make_export(directory: Path) -> Path:
    import torch

    from enfold import Enfold, get_preset
    from enfold.data.stats import Normalizer

    config = get_preset("tiny")
    torch.manual_seed(0)
    Enfold(config, components=("encoder", "action_head")).save_pretrained(directory)
    s, a = config.action_head.state_dim, config.action_head.action_dim
    stats = {
        config.data.state_key: {"mean": np.zeros(s), "std": np.ones(s)},
        config.data.action_key: {"mean": np.zeros(a), "std": np.ones(a), "min": -np.ones(a), "max": np.ones(a)},
    }
    Normalizer("mean_std", {k: {n: np.asarray(v, np.float32) for n, v in d.items()} for k, d in stats.items()}).save(
        directory / "norm_stats.json"
    )
    return directory


def observation(rng: np.random.Generator) -> dict:
    return {
        "observation/image": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
        "observation/state": rng.normal(size=4).astype(np.float32),
        "prompt": "push the puck to the goal",
    }


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


class Client:
    def __init__(self, number: int, role: str) -> None:
        self.number, self.role = number, role
        self.requests = self.answered = 0
        self.latencies: list[float] = []
        self.errors: collections.Counter = collections.Counter()
        self.well_formed_unanswered = 0


def error_kind(err: BaseException) -> str:
    text = str(err)
    if "bad request" in text:
        return "bad request (answered)"
    code = getattr(getattr(err, "rcvd", None), "code", None)
    if code == 1009:
        return "1009 too big (closed)"
    status = getattr(getattr(err, "response", None), "status_code", None)
    if status is not None:
        return f"HTTP {status} at handshake"
    return type(err).__name__


def run_client(client: Client, port: int, deadline: float, limit: int, max_bytes: int) -> None:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy
    from websockets.sync.client import connect

    rng = np.random.default_rng(client.number)

    def timed(policy, obs) -> None:
        started = time.perf_counter()
        policy.infer(obs)
        client.latencies.append((time.perf_counter() - started) * 1e3)
        client.answered += 1

    policy = None
    while time.monotonic() < deadline and client.requests < limit:
        client.requests += 1
        try:
            if client.role == "reconnecting":
                policy = WebsocketClientPolicy(host=HOST, port=port)
                try:
                    timed(policy, observation(rng))
                finally:
                    policy._ws.close()
                continue
            if policy is None:
                policy = WebsocketClientPolicy(host=HOST, port=port)
            if client.role == "well-formed":
                timed(policy, observation(rng))
                continue
            kind = client.requests % 10
            if kind == 0:  # oversized: the server closes the connection with 1009
                obs = observation(rng) | {"observation/image": np.zeros(max_bytes + 1, np.uint8)}
                policy.infer(obs)
            elif kind in (1, 2, 3):  # raw malformed frames on a connection of its own
                with connect(f"ws://{HOST}:{port}", max_size=None) as raw:
                    raw.recv()
                    frame = [rng.bytes(int(rng.integers(1, 300))), "a text frame", b"\x81\xa1"][kind - 1]
                    raw.send(frame)
                    reply = raw.recv()
                    if isinstance(reply, str) and reply.startswith("bad request"):
                        client.errors["bad request (answered)"] += 1
                        client.answered += 1
                    else:
                        client.errors["unexpected reply"] += 1
                continue
            else:  # malformed through the openpi client: wrong shapes, dtypes, missing keys
                obs = observation(rng)
                broken = [
                    {k: v for k, v in obs.items() if k != "observation/state"},
                    obs | {"observation/image": np.zeros((3, 3, 3), np.uint8)},
                    obs | {"observation/image": obs["observation/image"].astype(np.float64)},
                    obs | {"observation/state": np.zeros(99, np.float32)},
                    obs | {"prompt": 12},
                    {},
                ][kind - 4]
                policy.infer(broken)
            client.errors["answered with actions (unexpected)"] += 1
        except Exception as err:
            kind_name = error_kind(err)
            client.errors[kind_name] += 1
            if kind_name == "bad request (answered)":
                client.answered += 1
            if client.role != "hostile":
                client.well_formed_unanswered += 1
            if kind_name != "bad request (answered)":
                policy = None  # the connection is gone: reconnect


def percentile(values: list[float], q: float) -> str:
    return f"{np.percentile(values, q):.1f}" if values else "-"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--minutes", type=float, default=2.0)
    parser.add_argument("--max-requests", type=int, default=100_000, help="per client")
    parser.add_argument("--max-message-mb", type=float, default=1.0, help="the server's frame limit")
    parser.add_argument("--rss-bound-mb", type=float, default=50.0, help="largest server RSS growth accepted")
    parser.add_argument("--serve-args", default="", help="more `enfold serve` flags, e.g. '--rate-limit 20'")
    args = parser.parse_args()
    if args.clients < 3:
        raise SystemExit("--clients must be at least 3 (a hostile, a reconnecting and a well-formed one)")
    work = Path(tempfile.mkdtemp(prefix="serve-soak-"))
    export = make_export(work / "control")
    log_path = work / "serve.log"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "enfold.cli", "serve", str(export), "--host", HOST, "--port", "0"]
    command += ["--max-message-mb", str(args.max_message_mb), *args.serve_args.split()]
    with open(log_path, "w") as log:
        server = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=log, text=True, env=env)
    try:
        line = server.stdout.readline()
        found = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
        if not found:
            raise SystemExit(f"the server did not start: {line!r}\n{log_path.read_text()[-2000:]}")
        port = int(found.group(1))
        rss_start = rss_mb(server.pid)
        roles = ["hostile", "reconnecting", *["well-formed"] * (args.clients - 2)]
        clients = [Client(i, role) for i, role in enumerate(roles)]
        max_bytes = int(args.max_message_mb * 2**20)
        started = time.monotonic()
        deadline = started + 60 * args.minutes
        threads = [
            threading.Thread(target=run_client, args=(c, port, deadline, args.max_requests, max_bytes), daemon=True)
            for c in clients
        ]
        for thread in threads:
            thread.start()
        rss_peak = rss_start
        while any(t.is_alive() for t in threads):
            time.sleep(1.0)
            if server.poll() is not None:
                raise SystemExit(f"the server died (exit {server.returncode})\n{log_path.read_text()[-2000:]}")
            rss_peak = max(rss_peak, rss_mb(server.pid))
        wall = time.monotonic() - started
        rss_end = rss_mb(server.pid)
        alive = server.poll() is None
    finally:
        server.terminate()
        server.wait(timeout=30)
    log_text = log_path.read_text()
    print(
        f"serve soak: {args.clients} clients for {wall:.0f} s on {HOST}, {platform.machine()} {platform.system()}, "
        f"{os.cpu_count()} CPUs, server: 1 torch thread, tiny preset, `{' '.join(command[3:5])} ... "
        f"{' '.join(command[7:])}`"
    )
    print("| client | role | requests | answered | p50 ms | p99 ms | errors by kind |")
    print("|---|---|---|---|---|---|---|")
    for c in clients:
        errors = ", ".join(f"{k}: {v}" for k, v in sorted(c.errors.items())) or "none"
        print(
            f"| {c.number} | {c.role} | {c.requests} | {c.answered} | {percentile(c.latencies, 50)} | "
            f"{percentile(c.latencies, 99)} | {errors} |"
        )
    served = sum(c.answered for c in clients)
    unanswered = sum(c.well_formed_unanswered for c in clients)
    print(
        f"requests answered: {served} ({served / wall:.1f}/s); well-formed requests unanswered: {unanswered}; "
        f"server alive at the end: {alive}; server RSS start {rss_start:.0f} MB, peak {rss_peak:.0f} MB, end "
        f"{rss_end:.0f} MB (growth {rss_end - rss_start:+.0f} MB, bound {args.rss_bound_mb:.0f}); server log "
        f"{len(log_text.splitlines())} lines, {len(log_text.encode()) / 1024:.0f} KiB "
        f"({log_text.count('were held back')} held-back summaries)"
    )
    ok = alive and unanswered == 0 and rss_end - rss_start <= args.rss_bound_mb
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
