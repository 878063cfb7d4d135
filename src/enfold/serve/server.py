"""`enfold serve CKPT`: a control export behind openpi's websocket policy protocol.

openpi's client (``openpi_client.websocket_client_policy.WebsocketClientPolicy``, and ``ActionChunkBroker`` around
it) works against this server unchanged. The protocol:

- **connect**: a websocket on any path of ``ws://HOST:PORT``. With an API key set, the handshake must carry the
  header ``Authorization: Api-Key <key>`` (what the client sends for ``api_key=``); otherwise it is refused with
  HTTP 401 before any websocket exists. ``GET /healthz`` answers ``200 OK`` (no key needed) once the model is
  loaded and warmed up: the port is bound only then.
- **first message**: the server sends its metadata, one msgpack map (`PolicyServer.metadata`: views and their
  shapes, state/action sizes, action horizon, the observation mapping, clamping, the message-size limit).
- **each request**: one binary frame holding a msgpack map (arrays in openpi's msgpack-numpy layout, see `wire`), in
  either layout of `mapping`: enfold-native ``{"views": {name: image}, "state", "instruction"}``, or flat keys mapped
  by an `ObservationMapping` (``--obs-map JSON|FILE``), by default openpi's LIBERO keys: ``observation/image`` ->
  first view, ``observation/wrist_image`` -> second view, ``observation/<view name>`` -> any further view,
  ``observation/state`` -> state, ``prompt`` -> instruction, ``seed`` -> optional seed, ``reset`` -> optional
  episode start (for an action head that reads a state history, metadata ``state_history`` > 1: each connection
  keeps the states of its own requests; ``reset: true`` clears them). Images are uint8 (H, W, 3): at
  the view's size (the metadata lists them), or any other, which is fitted to it as training fitted the dataset's
  frames (`enfold.processor`; the metadata's ``image_fit``: resize, or centre-crop then resize). The reply is one
  binary frame ``{"actions": float32 (horizon, action_dim), "policy_timing": {"infer_ms", "model_ms"},
  "server_timing": {"infer_ms", "queue_ms"[, "prev_total_ms"]}}``: actions in the dataset's units, clamped to its
  action bounds unless ``--no-clamp-actions``. An integer under the mapping's ``seed`` key restarts the action noise
  for that request (reproducible remote evaluation); otherwise the server's one noise stream, started at ``--seed``
  after warm-up, continues across requests and clients.
- **errors**: a request that cannot be answered gets one *text* frame, ``"bad request: <what is wrong>"`` (naming
  the key, dtype or shape) or ``"inference failed: <error>"``; openpi's client raises it as
  ``RuntimeError("Error in inference server: ...")``. The connection stays open, the next request is served, and
  other clients never notice. A frame over ``--max-message-mb`` is refused unread: the connection is closed with
  code 1009 (message too big), as websockets does. Past ``--max-connections`` open connections a handshake is
  refused with HTTP 503.
- **limits**: each connection is held to ``--rate-limit`` requests per second (a token bucket of ``--rate-burst``
  requests): a request over it waits, unanswered, until the bucket allows it, so a client that floods one
  connection (well-formed frames or not) is slowed to the limit and nobody else notices; a well-behaved client under
  the limit never waits. Warnings about one client (refused requests, refused handshakes) are logged at most
  ``--log-rate`` times a minute per client address and kind (the connection opened/closed lines too, at INFO); what
  is held back is counted in one line when the minute ends, so a hostile client cannot fill the disk with its log.

Inference runs on one worker thread, off the event loop, so handshakes, /healthz and error replies stay prompt while
a chunk is computed; requests from all clients are answered in arrival order. Only the encoder and the action head
are loaded (`ControlPolicy.load`), never the generator or the VAE.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import hmac
import http
import logging
import os
import signal
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

import numpy as np

from ..history import StateHistory
from .mapping import ObservationMapping, RequestError
from .wire import WireError, pack, unpack

if TYPE_CHECKING:
    from websockets.asyncio.server import Request, Response, ServerConnection

    from ..policy import ControlPolicy

logger = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8000
DEFAULT_MAX_MESSAGE_BYTES = 64 * 2**20
API_KEY_ENV = "ENFOLD_SERVE_API_KEY"
HEALTH_PATH = "/healthz"
WARMUP_INSTRUCTION = "warm up"
DEFAULT_RATE_LIMIT = 50.0  # requests per second per connection (a robot asks for a chunk a few times a second)
DEFAULT_LOG_RATE = 20  # warnings per minute per client address and kind
LOG_WINDOW_S = 60.0


class TokenBucket:
    """``rate`` tokens a second, at most ``burst`` held; `delay()` takes one and says how long to wait for it."""

    def __init__(self, rate: float, burst: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.rate, self.burst, self.clock = rate, burst, clock
        self.tokens, self.updated = burst, clock()

    def delay(self) -> float:
        now = self.clock()
        self.tokens = min(self.burst, self.tokens + (now - self.updated) * self.rate)
        self.updated = now
        self.tokens -= 1.0
        return 0.0 if self.tokens >= 0 else -self.tokens / self.rate


class LogLimiter:
    """At most ``per_window`` warnings per (kind, client address) in each ``window_s``; the rest are counted and
    reported in one line when the key logs again after its window ended (0: no limit). Bounded in memory."""

    MAX_KEYS = 4096

    def __init__(
        self,
        per_window: int,
        window_s: float = LOG_WINDOW_S,
        log: logging.Logger | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.per_window, self.window_s, self.clock = per_window, window_s, clock
        self.log = log or logger
        self._keys: dict[tuple[str, str], list[float]] = {}  # key -> [window start, logged, held back]

    def warning(self, kind: str, client: str, message: str, *args: Any, level: int = logging.WARNING) -> None:
        if self.per_window <= 0:
            self.log.log(level, message, *args)
            return
        now = self.clock()
        key = (kind, client)
        entry = self._keys.get(key)
        if entry is None or now - entry[0] >= self.window_s:
            if entry is not None and entry[2]:
                self.log.warning(
                    "%d more %s messages about %s were held back in %.0f s", entry[2], kind, client, now - entry[0]
                )
            if len(self._keys) >= self.MAX_KEYS:
                self._forget(now)
            entry = self._keys[key] = [now, 0, 0]
        if entry[1] < self.per_window:
            entry[1] += 1
            self.log.log(level, message, *args)
        else:
            entry[2] += 1

    def _forget(self, now: float) -> None:
        """Drop the keys whose window ended (their held-back counts are reported), then the oldest if still full."""
        for key, (start, _, held) in list(self._keys.items()):
            if now - start >= self.window_s:
                if held:
                    self.log.warning("%d more %s messages about %s were held back", held, *key)
                del self._keys[key]
        while len(self._keys) >= self.MAX_KEYS:
            key = min(self._keys, key=lambda k: self._keys[k][0])
            if self._keys[key][2]:
                self.log.warning("%d more %s messages about %s were held back", self._keys[key][2], *key)
            del self._keys[key]


def _state_history(policy: Any) -> int:
    """How many states the policy's action head reads (1 for policies that keep none)."""
    return int(getattr(policy, "state_history", 1))


def _client(address: Any) -> str:
    """A client's address without its port (a reconnecting client gets a new port each time)."""
    return str(address[0]) if isinstance(address, tuple) and address else str(address)


def _describe(err: BaseException) -> str:
    if isinstance(err, KeyError) and err.args:
        return str(err.args[0])
    return str(err) or type(err).__name__


class PolicyServer:
    """Serves one `ControlPolicy` to openpi-protocol clients; `start` (a background thread) or `serve_forever`."""

    def __init__(
        self,
        policy: ControlPolicy,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        api_key: str | None = None,
        mapping: ObservationMapping | None = None,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        warmup_steps: int = 2,
        seed: int = 0,
        max_connections: int = 32,
        rate_limit: float | None = DEFAULT_RATE_LIMIT,
        rate_burst: float | None = None,
        log_rate: int = DEFAULT_LOG_RATE,
    ) -> None:
        """``rate_limit``: requests per second per connection (None or 0: no limit), in bursts of ``rate_burst``
        (default: one second's worth, at least 1); ``log_rate``: warnings a minute per client and kind (0: all)."""
        if api_key is not None and not api_key:
            raise ValueError("the API key must not be empty (leave it out to serve without one)")
        if max_message_bytes < 1024:
            raise ValueError(f"max_message_bytes must be at least 1024, got {max_message_bytes}")
        if warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {warmup_steps}")
        if max_connections < 1:
            raise ValueError(f"max_connections must be >= 1, got {max_connections}")
        if rate_limit is not None and rate_limit < 0:
            raise ValueError(f"rate_limit must be >= 0 (0: no limit), got {rate_limit}")
        if rate_burst is not None and rate_burst < 1:
            raise ValueError(f"rate_burst must be >= 1, got {rate_burst}")
        if log_rate < 0:
            raise ValueError(f"log_rate must be >= 0 (0: no limit), got {log_rate}")
        self.rate_limit = rate_limit or None
        self.rate_burst = rate_burst or (max(1.0, rate_limit) if rate_limit else None)
        self.warnings = LogLimiter(log_rate)
        self.policy = policy
        self.host = host
        self.port = port
        self.mapping = mapping or ObservationMapping()
        self.view_shapes = dict(policy.view_shapes)
        self.mapping.view_keys(list(self.view_shapes))  # a mapping that misses a view fails here, not per request
        self.max_message_bytes = max_message_bytes
        self.warmup_steps = warmup_steps
        self.seed = seed
        self.max_connections = max_connections
        self._open_connections = 0  # touched only on the event loop
        self._expected_auth = None if api_key is None else f"Api-Key {api_key}".encode()
        self._executor: ThreadPoolExecutor | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self.metadata = self._metadata()

    # --- what the client is told --------------------------------------------------------------------------------

    def _metadata(self) -> dict[str, Any]:
        from .. import __version__

        policy = self.policy
        bounds = getattr(policy, "action_bounds", None)
        return {
            "server": "enfold",
            "version": __version__,
            "checkpoint": str(getattr(policy, "source", "")),
            "views": {name: [h, w, 3] for name, (h, w) in self.view_shapes.items()},
            # how a camera image becomes a view of that size (enfold.processor.fit_image): "resize" or "crop"
            "image_fit": policy.config.data.image_fit,
            "state_dim": int(policy.state_dim),
            # > 1: the action head also reads the states of this connection's previous requests (send reset: true
            # with an episode's first request)
            "state_history": _state_history(policy),
            "action_dim": int(policy.action_dim),
            "action_horizon": int(policy.config.temporal.action_horizon),
            "observation_mapping": self.mapping.to_dict(list(self.view_shapes)),
            "clamp_actions": bool(getattr(policy, "clamp_actions", False) and bounds is not None),
            "action_bounds": None if bounds is None else {"min": bounds[0].tolist(), "max": bounds[1].tolist()},
            "max_message_bytes": self.max_message_bytes,
            "api_key_required": self._expected_auth is not None,
        }

    # --- inference (on the worker thread) -----------------------------------------------------------------------

    def _dummy_observation(self) -> dict[str, Any]:
        return {
            "views": {name: np.zeros((h, w, 3), np.uint8) for name, (h, w) in self.view_shapes.items()},
            "state": np.zeros(self.policy.state_dim, np.float32),
            "instruction": WARMUP_INSTRUCTION,
        }

    def _warm_up(self) -> None:
        started = time.perf_counter()
        for _ in range(self.warmup_steps):
            self.policy.infer(self._dummy_observation(), StateHistory(_state_history(self.policy)))
        self.policy.reseed(self.seed)  # the served stream starts where a freshly loaded policy's would
        logger.info("warmed up with %d inferences in %.0f ms", self.warmup_steps, (time.perf_counter() - started) * 1e3)

    def _infer(
        self, observation: dict[str, Any], seed: int | None, queued: float, history: StateHistory
    ) -> tuple[np.ndarray, dict, dict]:
        started = time.perf_counter()
        if seed is not None:
            self.policy.reseed(seed)
        actions = np.ascontiguousarray(self.policy.infer(observation, history), dtype=np.float32)
        timing = self.policy.last_timing
        policy_timing = {} if timing is None else {"infer_ms": timing.total_ms, "model_ms": timing.model_ms}
        server_timing = {"infer_ms": (time.perf_counter() - started) * 1e3, "queue_ms": (started - queued) * 1e3}
        return actions, policy_timing, server_timing

    # --- one connection -----------------------------------------------------------------------------------------

    async def _reply(self, message: bytes | str, history: StateHistory) -> dict[str, Any] | str:
        """The answer to one request: the reply map, or the text of the error frame saying what went wrong."""
        try:
            if isinstance(message, str):
                raise RequestError("send observations as binary msgpack frames, not text frames")
            request = unpack(message)
            observation, seed = self.mapping.observation(request, self.view_shapes)
            if self.mapping.starts_episode(request):
                history.reset()
            assert self._executor is not None
            loop = asyncio.get_running_loop()
            actions, policy_timing, server_timing = await loop.run_in_executor(
                self._executor, self._infer, observation, seed, time.perf_counter(), history
            )
        except (WireError, RequestError) as err:
            return f"bad request: {err}"
        except (KeyError, TypeError, ValueError) as err:  # ControlPolicy's own input checks
            return f"bad request: {_describe(err)}"
        except Exception as err:
            logger.exception("inference failed")
            return f"inference failed: {type(err).__name__}: {_describe(err)}"
        return {"actions": actions, "policy_timing": policy_timing, "server_timing": server_timing}

    async def _connection(self, websocket: ServerConnection) -> None:
        from websockets.exceptions import ConnectionClosed

        peer = websocket.remote_address
        self.warnings.warning("connection", _client(peer), "connection from %s opened", peer, level=logging.INFO)
        prev_total_ms: float | None = None
        history = StateHistory(_state_history(self.policy))  # this connection's own states (for a history head)
        bucket = TokenBucket(self.rate_limit, self.rate_burst) if self.rate_limit else None
        self._open_connections += 1
        try:
            await websocket.send(pack(self.metadata))
            while True:
                message = await websocket.recv()
                if bucket is not None and (wait := bucket.delay()) > 0:
                    await asyncio.sleep(wait)  # over this connection's rate: served when the bucket allows
                started = time.perf_counter()
                reply = await self._reply(message, history)
                if isinstance(reply, str):
                    self.warnings.warning("request", _client(peer), "request from %s refused: %s", peer, reply[:300])
                    await websocket.send(reply)
                    continue
                if prev_total_ms is not None:
                    # openpi's field: the previous round (receive to sent), which a reply cannot include itself
                    reply["server_timing"]["prev_total_ms"] = prev_total_ms
                await websocket.send(pack(reply))
                prev_total_ms = (time.perf_counter() - started) * 1e3
        except ConnectionClosed as closed:
            self.warnings.warning(
                "connection", _client(peer), "connection from %s closed (%s)", peer, closed, level=logging.INFO
            )
        finally:
            self._open_connections -= 1

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        """Before the handshake: answer /healthz, refuse a missing or wrong API key (401), then a connection over
        the limit (503)."""
        if urlsplit(request.path).path == HEALTH_PATH:
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self._expected_auth is not None:
            given = request.headers.get("Authorization", "").encode("utf-8", "replace")
            if not hmac.compare_digest(given, self._expected_auth):
                self.warnings.warning(
                    "handshake",
                    _client(connection.remote_address),
                    "connection from %s refused: missing or wrong API key",
                    connection.remote_address,
                )
                return connection.respond(
                    http.HTTPStatus.UNAUTHORIZED,
                    "missing or wrong API key: send the header 'Authorization: Api-Key <key>' "
                    "(WebsocketClientPolicy(..., api_key=KEY))\n",
                )
        if self._open_connections >= self.max_connections:
            self.warnings.warning(
                "handshake",
                _client(connection.remote_address),
                "connection from %s refused: %d connections open",
                connection.remote_address,
                self._open_connections,
            )
            return connection.respond(
                http.HTTPStatus.SERVICE_UNAVAILABLE,
                f"the server holds its limit of {self.max_connections} connections\n",
            )
        return None

    # --- life cycle ---------------------------------------------------------------------------------------------

    async def _serve(self, on_ready: Callable[[], None]) -> None:
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        async with serve(
            self._connection,
            self.host,
            self.port,
            process_request=self._process_request,
            max_size=self.max_message_bytes,
            max_queue=2,  # a client waits for each reply: no need to buffer many frames of up to max_size each
            compression=None,  # as openpi; also no decompression bombs
        ) as server:
            self.port = next(iter(server.sockets)).getsockname()[1]
            on_ready()
            await self._stop.wait()

    def _prepare(self) -> None:
        if self._executor is not None:
            raise RuntimeError("the server is already running")
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="enfold-infer")
        # on the thread that serves, so whatever the first call initializes lives where it is used
        self._executor.submit(self._warm_up).result()

    def _release(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True)
        self._executor = self._loop = self._stop = self._thread = None

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def start(self, timeout: float = 60.0) -> PolicyServer:
        """Warm up, then serve from a background thread; returns once the port is bound (`port` holds it)."""
        self._prepare()
        ready, failure = threading.Event(), []

        def run() -> None:
            try:
                asyncio.run(self._serve(ready.set))
            except BaseException as err:
                failure.append(err)
                ready.set()

        self._thread = threading.Thread(target=run, name="enfold-serve", daemon=True)
        self._thread.start()
        if not ready.wait(timeout) or failure:
            self.stop()
            if failure:
                raise OSError(f"cannot serve on {self.host}:{self.port}: {failure[0]}") from failure[0]
            raise TimeoutError(f"the server did not start within {timeout} s")
        logger.info("serving %s on %s", self.metadata["checkpoint"], self.url)
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Close every connection (code 1001), unbind the port and end the worker thread."""
        loop, stop, thread = self._loop, self._stop, self._thread
        if loop is not None and stop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop ended meanwhile
                loop.call_soon_threadsafe(stop.set)
        if thread is not None:
            thread.join(timeout)
        self._release()

    def serve_forever(self, on_ready: Callable[[PolicyServer], None] | None = None) -> None:
        """Warm up and serve in this thread until SIGINT or SIGTERM."""
        self._prepare()

        async def main() -> None:
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                # not the main thread, or no signals here: nothing to install
                with contextlib.suppress(NotImplementedError, RuntimeError):
                    # runs in the loop, so after `_serve` has created the stop event
                    loop.add_signal_handler(sig, lambda: self._stop.set())
            await self._serve(lambda: on_ready(self) if on_ready else None)

        try:
            asyncio.run(main())
        finally:
            self._release()

    def __enter__(self) -> PolicyServer:
        return self.start() if self._thread is None else self

    def __exit__(self, *exc: object) -> None:
        self.stop()


# --- the command ------------------------------------------------------------------------------------------------


def add_command(sub: argparse._SubParsersAction) -> None:
    """``enfold serve CKPT [--host] [--port] [--api-key] [--obs-map] [--no-clamp-actions] ...``."""
    serve = sub.add_parser(
        "serve",
        help="serve a control export over openpi's websocket protocol (openpi-client works unchanged)",
        description=__doc__.split("\n\n")[0],
    )
    serve.add_argument("checkpoint", metavar="CKPT", help="a control-only export directory (RUN_DIR/control)")
    serve.add_argument("--host", default=DEFAULT_HOST, help="address to bind (default %(default)s: this machine only)")
    serve.add_argument("--port", type=int, default=DEFAULT_PORT, help="port (default %(default)s; 0 picks a free one)")
    serve.add_argument(
        "--api-key", help=f"require 'Authorization: Api-Key KEY' at the handshake (default: ${API_KEY_ENV} if set)"
    )
    serve.add_argument(
        "--obs-map",
        metavar="JSON",
        help='request keys -> inputs, inline or a file: {"views": {"observation/image": "front", ...}, '
        '"state": ["observation/state"], "instruction": "prompt", "seed": "seed"} (default: openpi LIBERO keys)',
    )
    serve.add_argument(
        "--clamp-actions",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="clamp actions to the dataset's action bounds (default: on)",
    )
    serve.add_argument(
        "--max-message-mb",
        type=float,
        default=DEFAULT_MAX_MESSAGE_BYTES / 2**20,
        help="largest request accepted, MiB (default %(default)s)",
    )
    serve.add_argument("--warmup", type=int, default=2, help="dummy inferences before serving (default %(default)s)")
    serve.add_argument("--seed", type=int, default=0, help="seed of the action noise stream (default %(default)s)")
    serve.add_argument("--max-connections", type=int, default=32, help="open connections at most (default %(default)s)")
    serve.add_argument(
        "--rate-limit",
        type=float,
        default=DEFAULT_RATE_LIMIT,
        help="requests per second per connection; more wait (default %(default)s; 0: no limit)",
    )
    serve.add_argument("--rate-burst", type=float, help="requests a connection may send at once (default: a second's)")
    serve.add_argument(
        "--log-rate",
        type=int,
        default=DEFAULT_LOG_RATE,
        help="warnings per minute per client address and kind; the rest are counted (default %(default)s; 0: all)",
    )
    serve.add_argument("--device", help="torch device (default: cuda if available, else cpu)")
    serve.set_defaults(func=_serve_command)


def server_from_args(args: argparse.Namespace) -> PolicyServer:
    """The server the command line describes, loaded but not started."""
    import torch

    from ..policy import ControlPolicy

    mapping = ObservationMapping.from_json(args.obs_map) if args.obs_map else ObservationMapping()
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if not Path(args.checkpoint).is_dir():
        raise FileNotFoundError(f"{args.checkpoint}: no such checkpoint directory")
    policy = ControlPolicy.load(args.checkpoint, device=device, clamp_actions=args.clamp_actions, seed=args.seed)
    api_key = args.api_key if args.api_key is not None else os.environ.get(API_KEY_ENV) or None
    return PolicyServer(
        policy,
        host=args.host,
        port=args.port,
        api_key=api_key,
        mapping=mapping,
        max_message_bytes=int(args.max_message_mb * 2**20),
        warmup_steps=args.warmup,
        seed=args.seed,
        max_connections=args.max_connections,
        rate_limit=args.rate_limit,
        rate_burst=args.rate_burst,
        log_rate=args.log_rate,
    )


def _serve_command(args: argparse.Namespace) -> int:
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    # websockets' own per-connection INFO lines ("connection open", "connection rejected") are not rate-limited;
    # the server logs each connection itself, through its log limiter
    logging.getLogger("websockets").setLevel(logging.WARNING)
    server = server_from_args(args)

    def ready(s: PolicyServer) -> None:
        print(f"enfold serve: listening on {s.url} (health: http://{s.host}:{s.port}{HEALTH_PATH})", flush=True)

    server.serve_forever(ready)
    return 0
