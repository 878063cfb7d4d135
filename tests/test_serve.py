"""enfold serve: openpi's own client (openpi-client 0.1.2) against the server, and 1,000 hostile requests."""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

import msgpack
import numpy as np
import pytest
import torch
from openpi_client import msgpack_numpy
from openpi_client.action_chunk_broker import ActionChunkBroker
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.exceptions import ConnectionClosedError, InvalidStatus
from websockets.sync.client import connect

from conftest import sampled_preset
from enfold import Enfold, get_preset
from enfold.data.stats import Normalizer
from enfold.policy import ControlPolicy
from enfold.serve import ObservationMapping, PolicyServer, RequestError, add_command, wire
from enfold.serve.server import LogLimiter, TokenBucket, server_from_args

# openpi-client 0.1.2 calls websockets' connect() outside a context manager, which websockets >= 14 flags
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

API_KEY = "s3cret-key"
MAX_MESSAGE = 1 << 20  # small, so that "huge" requests are cheap to send
INSTRUCTION = "push the puck to the goal"


@pytest.fixture(scope="module")
def control_dir(tmp_path_factory):
    """A tiny random control export with stats that make unnormalizing and clamping visible."""
    config = sampled_preset()  # seeded noise streams are what the server's seeds restart
    torch.manual_seed(0)
    directory = tmp_path_factory.mktemp("serve") / "control"
    Enfold(config, components=("encoder", "action_head")).save_pretrained(directory)
    s, a = config.action_head.state_dim, config.action_head.action_dim
    stats = {
        config.data.state_key: {"mean": np.linspace(-1, 1, s), "std": np.full(s, 2.0)},
        config.data.action_key: {
            "mean": np.linspace(0.1, 0.4, a),
            "std": np.full(a, 0.5),
            "min": np.full(a, -0.2),
            "max": np.full(a, 0.6),
        },
    }
    stats = {k: {n: np.asarray(v, np.float32) for n, v in d.items()} for k, d in stats.items()}
    Normalizer("mean_std", stats).save(directory / "norm_stats.json")
    return directory


@pytest.fixture(scope="module")
def reference(control_dir):
    return ControlPolicy.load(control_dir)


def libero_observation(variant: int = 0, **extra) -> dict:
    rng = np.random.default_rng(variant)
    return {
        "observation/image": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
        "observation/state": rng.normal(size=4),
        "prompt": INSTRUCTION,
        **extra,
    }


def native(obs: dict) -> dict:
    return {
        "views": {"scene": obs["observation/image"], "gripper": obs["observation/wrist_image"]},
        "state": obs["observation/state"],
        "instruction": obs["prompt"],
    }


def expected_chunk(reference: ControlPolicy, obs: dict, seed: int, calls: int = 1) -> list[np.ndarray]:
    reference.reseed(seed)
    return [reference.infer(native(obs)) for _ in range(calls)]


class CountingPolicy:
    """A ControlPolicy that counts its inferences and can hold them until released."""

    def __init__(self, policy: ControlPolicy, gated: bool = False) -> None:
        self._policy = policy
        self.calls = 0
        self.entered = threading.Event()
        self.release = threading.Event()
        if not gated:
            self.release.set()

    def infer(self, observation, history=None):
        self.calls += 1
        self.entered.set()
        assert self.release.wait(60), "the test never released the inference"
        return self._policy.infer(observation, history)

    def __getattr__(self, name):
        return getattr(self._policy, name)


@pytest.fixture(scope="module")
def served(control_dir):
    policy = CountingPolicy(ControlPolicy.load(control_dir))
    server = PolicyServer(policy, port=0, api_key=API_KEY, max_message_bytes=MAX_MESSAGE, rate_limit=None).start()
    assert policy.calls == 2, "the server must warm up (2 inferences) before it binds its port"
    yield server
    server.stop()


def client(server: PolicyServer, api_key: str | None = API_KEY) -> WebsocketClientPolicy:
    return WebsocketClientPolicy(host="127.0.0.1", port=server.port, api_key=api_key)


def healthz(port: int, timeout: float = 5.0) -> tuple[int, str]:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=timeout) as response:
        return response.status, response.read().decode()


def test_metadata_health_and_api_key(served):
    assert served.host == "127.0.0.1"
    assert healthz(served.port) == (200, "OK\n")
    meta = client(served).get_server_metadata()
    assert meta["views"] == {"scene": [64, 64, 3], "gripper": [64, 64, 3]}
    assert (meta["state_dim"], meta["action_dim"], meta["action_horizon"]) == (
        4,
        4,
        get_preset("tiny").temporal.action_horizon,
    )
    assert meta["observation_mapping"]["views"] == {"observation/image": "scene", "observation/wrist_image": "gripper"}
    assert meta["clamp_actions"]
    np.testing.assert_allclose([meta["action_bounds"]["min"], meta["action_bounds"]["max"]], [[-0.2] * 4, [0.6] * 4])
    assert meta["max_message_bytes"] == MAX_MESSAGE and meta["api_key_required"]
    for key in (None, "wrong", API_KEY + "x"):
        with pytest.raises(InvalidStatus) as refused:
            client(served, api_key=key)
        assert refused.value.response.status_code == 401
        assert b"Api-Key" in refused.value.response.body


def test_actions_equal_control_policy(served, reference):
    obs = libero_observation(1, seed=123)
    first, second = expected_chunk(reference, obs, 123, calls=2)
    policy = client(served)
    reply = policy.infer(obs)
    np.testing.assert_array_equal(reply["actions"], first)
    assert reply["actions"].dtype == np.float32 and reply["actions"].shape == (
        get_preset("tiny").temporal.action_horizon,
        4,
    )
    low, high = np.float32(-0.2), np.float32(0.6)  # clamped to the dataset's bounds (and some actions hit them)
    assert reply["actions"].min() >= low and reply["actions"].max() <= high
    assert np.isin(reply["actions"], [low, high]).any()
    assert {"infer_ms", "model_ms"} <= set(reply["policy_timing"]) and "infer_ms" in reply["server_timing"]
    # without a seed the server's noise stream goes on, exactly as the local policy's does
    unseeded = {k: v for k, v in obs.items() if k != "seed"}
    reply = policy.infer(unseeded)
    np.testing.assert_array_equal(reply["actions"], second)
    assert "prev_total_ms" in reply["server_timing"]
    # the enfold-native layout, with the same seed, gives the same chunk
    np.testing.assert_array_equal(policy.infer({**native(obs), "seed": 123})["actions"], first)


def test_action_chunk_broker(served, reference):
    obs = libero_observation(2, seed=7)
    (chunk,) = expected_chunk(reference, obs, 7)
    broker = ActionChunkBroker(client(served), action_horizon=4)
    steps = [broker.infer(obs) for _ in range(5)]
    for i in range(4):
        np.testing.assert_array_equal(steps[i]["actions"], chunk[i])
    # step 5 comes from a new chunk: same seed, so its first action again
    np.testing.assert_array_equal(steps[4]["actions"], chunk[0])


def _hostile_requests(rng: np.random.Generator):
    """(kind, payload, expected substring of the error) for requests sent through openpi's client."""
    good = libero_observation(3)
    cases = [
        ("missing view", {k: v for k, v in good.items() if k != "observation/image"}, "'observation/image'"),
        ("missing state", {k: v for k, v in good.items() if k != "observation/state"}, "'observation/state'"),
        ("missing prompt", {k: v for k, v in good.items() if k != "prompt"}, "'prompt'"),
        ("empty", {}, "lacks"),
        ("float image", {**good, "observation/image": good["observation/image"].astype(np.float32)}, "uint8"),
        ("int8 image", {**good, "observation/wrist_image": good["observation/wrist_image"].view(np.int8)}, "uint8"),
        ("two-channel image", {**good, "observation/image": np.zeros((32, 32, 2), np.uint8)}, "(H, W, 3)"),
        ("gray image", {**good, "observation/image": np.zeros((64, 64), np.uint8)}, "(H, W, 3)"),
        ("empty image", {**good, "observation/image": np.zeros((0, 64, 3), np.uint8)}, "(H, W, 3)"),
        ("image is a list", {**good, "observation/image": [1, 2, 3]}, "NumPy uint8 image"),
        ("long state", {**good, "observation/state": np.zeros(7)}, "shape"),
        ("3-d state", {**good, "observation/state": np.zeros((1, 1, 4))}, "shape"),
        ("bool state", {**good, "observation/state": np.ones(4, bool)}, "numeric"),
        ("string state", {**good, "observation/state": "0 0 0 0"}, "numeric"),
        ("nan state", {**good, "observation/state": np.full(4, np.nan)}, "non-finite"),
        ("ragged list state", {**good, "observation/state": [[1, 2], [3]]}, "numeric"),
        ("prompt is bytes", {**good, "prompt": b"open"}, "'prompt' must be a string"),
        ("prompt is an array", {**good, "prompt": np.zeros(3)}, "'prompt' must be a string"),
        (
            "batched images, single state",
            {
                **good,
                "observation/image": np.zeros((2, 64, 64, 3), np.uint8),
                "observation/wrist_image": np.zeros((2, 64, 64, 3), np.uint8),
            },
            "shape",
        ),
        ("negative seed", {**good, "seed": -1}, "'seed'"),
        ("float seed", {**good, "seed": 1.5}, "'seed'"),
        ("views not a map", {**good, "views": [1, 2]}, "'views'"),
        ("unknown native view", {"views": {"left": np.zeros((64, 64, 3), np.uint8)}}, "unknown views"),
        ("native without state", {"views": native(good)["views"], "instruction": "x"}, "'state'"),
    ]
    for i in range(600):
        kind, payload, expect = cases[i % len(cases)]
        if i >= len(cases):  # vary the wrong shapes and dtypes beyond the fixed cases
            # never a valid state: the last dimension is not 4
            shape = (*(int(n) for n in rng.integers(1, 9, rng.integers(0, 3))), int(rng.choice([1, 2, 3, 5, 8])))
            dtype = [np.float16, np.float64, np.int16, np.uint16, np.int64][int(rng.integers(5))]
            if i % 3 == 0:
                kind, payload, expect = "random image", {**good, "observation/image": np.zeros(shape, dtype)}, "uint8"
            elif i % 3 == 1:
                kind, payload, expect = "random state", {**good, "observation/state": np.zeros(shape)}, "state"
        yield kind, payload, expect


def _raw_frames(rng: np.random.Generator):
    """(kind, frame) for frames a client library would never send: the server must still answer them."""
    good = msgpack_numpy.packb(libero_observation(4))

    def fake(dtype, shape, data: bytes = b"\0" * 8) -> bytes:
        image = {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}
        return msgpack.packb({**libero_observation(4), "observation/image": image}, default=msgpack_numpy.pack_array)

    cases = [
        ("object dtype", fake("|O8", [1])),
        ("complex dtype", fake("<c8", [1])),
        ("unicode dtype", fake("<U2", [1])),
        ("structured dtype", fake("i4,i4", [1])),
        ("garbage dtype", fake("not-a-dtype", [1])),
        ("dtype not a string", fake(7, [1])),
        ("huge declared shape", fake("|u1", [100000, 100000, 3])),
        ("negative shape", fake("|u1", [-8])),
        ("shape not a list", fake("|u1", "8")),
        ("data not bytes", fake("|u1", [8], data="abcdefgh")),
        ("bad scalar", msgpack.packb({b"__npgeneric__": True, b"data": 1 << 63, b"dtype": "<i8"})),
        ("msgpack int", msgpack.packb(5)),
        ("msgpack list", msgpack.packb([1, 2, 3])),
        ("extension type", msgpack.packb({"prompt": msgpack.ExtType(5, b"xx")})),
        ("deep nesting", b"\x91" * 100_000),
        ("truncated", good[: len(good) // 2]),
        ("trailing bytes", good + b"\x00"),
        ("text frame", "observation/image"),
        ("empty frame", b""),
        ("int map key", b"\x81\x01\x02"),
    ]
    for i in range(320):
        if i < len(cases):
            yield cases[i]
        else:
            yield "random bytes", rng.bytes(int(rng.integers(1, 200)))


def test_thousand_hostile_requests_then_valid(served, reference, capsys):
    rng = np.random.default_rng(0)
    started = time.perf_counter()
    answered = refused_size = refused_auth = 0
    policy = client(served)  # one connection for all: an error reply leaves it open
    for kind, payload, expect in _hostile_requests(rng):
        with pytest.raises(RuntimeError) as err:
            policy.infer(payload)
        message = str(err.value)
        assert message.startswith("Error in inference server:\nbad request: "), (kind, message)
        assert expect in message, (kind, message)
        answered += 1
    with connect(f"ws://127.0.0.1:{served.port}", additional_headers={"Authorization": f"Api-Key {API_KEY}"}) as raw:
        raw.recv()  # metadata
        for kind, frame in _raw_frames(rng):
            raw.send(frame)
            reply = raw.recv()
            assert isinstance(reply, str) and reply.startswith("bad request: "), (kind, reply)
            answered += 1
    for i in range(20):  # over the size limit: refused unread, the connection closed with 1009
        huge = client(served)
        with pytest.raises(ConnectionClosedError) as err:
            huge.infer({"observation/image": np.zeros(MAX_MESSAGE + 1 + i, np.uint8)})
        assert err.value.rcvd is not None and err.value.rcvd.code == 1009
        refused_size += 1
    for i in range(60):  # no key, a wrong key, a wrong scheme
        headers = [None, {"Authorization": "Api-Key nope"}, {"Authorization": f"Bearer {API_KEY}"}][i % 3]
        with pytest.raises(InvalidStatus) as err:
            connect(f"ws://127.0.0.1:{served.port}", additional_headers=headers)
        assert err.value.response.status_code == 401
        refused_auth += 1
    hostile_s = time.perf_counter() - started
    assert answered + refused_size + refused_auth == 1000
    # the server is still up, and the connection that took 920 bad requests still gets the right actions
    assert healthz(served.port)[0] == 200
    obs = libero_observation(5, seed=99)
    np.testing.assert_array_equal(policy.infer(obs)["actions"], expected_chunk(reference, obs, 99)[0])
    with capsys.disabled():
        print(
            f"\n1000 hostile requests ({answered} answered, {refused_size} too big, {refused_auth} no key) in "
            f"{hostile_s:.2f} s"
        )


def test_inference_runs_off_the_event_loop(control_dir, reference):
    gated = CountingPolicy(ControlPolicy.load(control_dir), gated=True)
    gated.release.set()
    with PolicyServer(gated, port=0, warmup_steps=1, seed=5, max_connections=2) as server:
        gated.release.clear()
        gated.entered.clear()
        obs = libero_observation(6)
        result = {}
        worker = threading.Thread(target=lambda: result.update(client(server).infer(obs)))
        worker.start()
        assert gated.entered.wait(30)
        # while a chunk is being computed: /healthz, a new client's handshake and its error reply are prompt
        started = time.perf_counter()
        assert healthz(server.port, timeout=2)[0] == 200
        other = client(server, api_key=None)
        assert other.get_server_metadata()["views"]
        with pytest.raises(RuntimeError, match="lacks 'observation/image'"):
            other.infer({"prompt": "x"})
        assert time.perf_counter() - started < 2.0
        with pytest.raises(InvalidStatus) as refused:  # a third connection is over the limit
            client(server)
        assert refused.value.response.status_code == 503
        gated.release.set()
        worker.join(30)
    # after warm-up the served noise stream starts at --seed, as a freshly loaded policy's
    np.testing.assert_array_equal(result["actions"], expected_chunk(reference, obs, 5)[0])
    with pytest.raises(urllib.error.URLError):
        healthz(server.port, timeout=2)  # stopped: the port is closed


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_token_bucket_allows_a_burst_then_the_rate():
    clock = FakeClock()
    bucket = TokenBucket(rate=10, burst=3, clock=clock)
    assert [bucket.delay() for _ in range(3)] == [0.0, 0.0, 0.0]  # the burst
    assert bucket.delay() == pytest.approx(0.1) and bucket.delay() == pytest.approx(0.2)  # then 10 a second
    clock.now = 10.0  # idle: the bucket refills to its burst, no more
    assert [bucket.delay() for _ in range(3)] == [0.0, 0.0, 0.0] and bucket.delay() == pytest.approx(0.1)


def test_log_limiter_holds_back_and_counts(caplog):
    clock = FakeClock()
    limiter = LogLimiter(3, window_s=60, clock=clock)
    with caplog.at_level("WARNING", logger="enfold.serve.server"):
        for i in range(50):
            limiter.warning("request", "10.0.0.1", "refused %d", i)
        limiter.warning("request", "10.0.0.2", "another client")  # its own allowance
        limiter.warning("handshake", "10.0.0.1", "another kind")
        clock.now = 61.0
        limiter.warning("request", "10.0.0.1", "next minute")
    messages = [r.getMessage() for r in caplog.records]
    assert messages == [
        "refused 0",
        "refused 1",
        "refused 2",
        "another client",
        "another kind",
        "47 more request messages about 10.0.0.1 were held back in 61 s",
        "next minute",
    ]
    memory = LogLimiter(1, clock=clock)
    for i in range(LogLimiter.MAX_KEYS + 100):  # a client on ever new addresses: the table stays bounded
        memory.warning("request", f"client-{i}", "x")
    assert len(memory._keys) <= LogLimiter.MAX_KEYS


def test_rate_and_log_limits_on_a_flooding_connection(control_dir, caplog):
    policy = ControlPolicy.load(control_dir)
    with (
        caplog.at_level("WARNING", logger="enfold.serve.server"),
        PolicyServer(policy, port=0, warmup_steps=0, rate_limit=5, rate_burst=2, log_rate=5) as server,
    ):
        with connect(f"ws://127.0.0.1:{server.port}") as flood:
            flood.recv()  # metadata
            started = time.perf_counter()
            for _ in range(12):  # bad frames back to back: 5 a second after a burst of 2 (2 s, above one inference)
                flood.send(b"\xc1")
                assert flood.recv().startswith("bad request: ")
            flooded_s = time.perf_counter() - started
        polite = client(server, api_key=None)  # a new connection has its own allowance: answered at once
        started = time.perf_counter()
        assert polite.infer(libero_observation(1))["actions"].shape[0] == policy.config.temporal.action_horizon
        polite_s = time.perf_counter() - started
    assert flooded_s >= (12 - 2) / 5 * 0.95, flooded_s
    assert polite_s < flooded_s
    refused = [r for r in caplog.records if "refused" in r.getMessage()]
    assert len(refused) == 5  # the other 7 warnings about this client are held back


def test_limits_on_the_command_line(control_dir):
    server = server_from_args(_parse(str(control_dir)))
    assert (server.rate_limit, server.rate_burst, server.warnings.per_window) == (50.0, 50.0, 20)
    server = server_from_args(_parse(str(control_dir), "--rate-limit", "0", "--log-rate", "0"))
    assert server.rate_limit is None and server.warnings.per_window == 0
    with pytest.raises(ValueError, match="rate_burst must be >= 1"):
        server_from_args(_parse(str(control_dir), "--rate-burst", "0.5"))


def test_wire_format_is_openpi_msgpack_numpy():
    value = {
        "image": np.arange(24, dtype=np.uint8).reshape(2, 4, 3),
        "state": np.linspace(0, 1, 5),
        "big_endian": np.arange(3, dtype=">i4"),
        "scalar": np.float32(2.5),
        "nested": {"empty": np.zeros((0, 7), np.int16), "prompt": "go", "raw": b"\x00\x01"},
    }
    ours = wire.pack(value)
    assert ours == msgpack_numpy.packb(value)  # byte for byte what openpi's client sends
    for decoded in (wire.unpack(msgpack_numpy.packb(value)), msgpack_numpy.unpackb(ours)):
        for key in ("image", "state", "big_endian"):
            np.testing.assert_array_equal(decoded[key], value[key])
        assert decoded["scalar"] == np.float32(2.5) and decoded["scalar"].dtype == np.float32
        assert decoded["nested"]["empty"].shape == (0, 7) and decoded["nested"]["raw"] == b"\x00\x01"
    decoded = wire.unpack(ours)
    assert decoded["big_endian"].dtype.isnative and decoded["image"].flags.writeable
    with pytest.raises(TypeError, match="dtype object"):
        wire.pack({"bad": np.array([None])})


def test_observation_mapping(tmp_path):
    views = ["front", "left_wrist", "right_wrist"]
    default = ObservationMapping()
    assert default.view_keys(views) == (
        ("observation/image", "front"),
        ("observation/wrist_image", "left_wrist"),
        ("observation/right_wrist", "right_wrist"),
    )
    spec = {"views": {"cam": "scene", "wrist": "gripper"}, "state": ["joints", "gripper"], "seed": None}
    path = tmp_path / "map.json"
    path.write_text(json.dumps(spec))
    for source in (json.dumps(spec), str(path)):
        mapping = ObservationMapping.from_json(source)
        assert mapping.views == (("cam", "scene"), ("wrist", "gripper")) and mapping.seed is None
    shapes = {"scene": (64, 64), "gripper": (64, 64)}
    image = np.zeros((64, 64, 3), np.uint8)
    request = {"cam": image, "wrist": image, "joints": np.arange(3.0), "gripper": np.float32(0.5), "prompt": "go"}
    observation, seed = mapping.observation(request, shapes)
    np.testing.assert_array_equal(observation["state"], [0, 1, 2, 0.5])
    assert seed is None and observation["instruction"] == "go" and set(observation["views"]) == {"scene", "gripper"}
    # openpi's ALOHA layout nests its images: "a/b" reads request["a"]["b"]
    aloha = ObservationMapping.from_dict(
        {"views": {"images/cam_high": "scene", "images/cam_wrist": "gripper"}, "state": "state"}
    )
    request = {"images": {"cam_high": image, "cam_wrist": image + 1}, "state": np.zeros(4), "prompt": "go"}
    observation, _ = aloha.observation(request, shapes)
    assert observation["views"]["gripper"][0, 0, 0] == 1 and observation["state"].shape == (4,)
    with pytest.raises(RequestError, match="lacks 'images/cam_wrist'"):
        aloha.observation({**request, "images": {"cam_high": image}}, shapes)
    for bad, message in [
        ('{"views": {"cam": "scene"}}', "absent \\['gripper'\\]"),
        ('{"view": {}}', "unknown fields"),
        ('{"state": "prompt"}', "two roles"),
        ("{not json", "not valid JSON"),
        (str(tmp_path / "absent.json"), "neither a JSON object nor a file"),
    ]:
        with pytest.raises(ValueError, match=message):
            ObservationMapping.from_json(bad).view_keys(list(shapes))


def test_port_in_use_is_a_clear_error(served):
    with pytest.raises(OSError, match=f"cannot serve on 127.0.0.1:{served.port}"):
        PolicyServer(served.policy, port=served.port, warmup_steps=0).start()
    assert healthz(served.port)[0] == 200  # the first server is untouched


def _parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="enfold")
    add_command(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(["serve", *argv])


def test_command_line(control_dir):
    args = _parse(str(control_dir))
    assert (args.host, args.port, args.api_key, args.clamp_actions, args.warmup) == ("127.0.0.1", 8000, None, True, 2)
    server = server_from_args(_parse(str(control_dir), "--no-clamp-actions", "--obs-map", '{"instruction": "task"}'))
    assert not server.policy.clamp_actions and not server.metadata["clamp_actions"]
    assert server.mapping.instruction == "task"
    with pytest.raises(FileNotFoundError, match="no such checkpoint"):
        server_from_args(_parse(str(control_dir / "absent")))
    with pytest.raises(ValueError, match="absent"):
        server_from_args(_parse(str(control_dir), "--obs-map", '{"views": {"cam": "scene"}}'))


def test_serve_command_subprocess(control_dir, tmp_path):
    """`enfold serve` as a process: prints its port, serves, enforces the key, exits 0 on SIGTERM."""
    script = (
        "import argparse, sys; from enfold.serve import add_command; p = argparse.ArgumentParser(); "
        "add_command(p.add_subparsers(dest='command')); a = p.parse_args(sys.argv[1:]); sys.exit(a.func(a))"
    )
    env = {**os.environ, "ENFOLD_SERVE_API_KEY": API_KEY}
    command = [sys.executable, "-c", script, "serve", str(control_dir), "--port", "0", "--warmup", "0"]
    log = tmp_path / "serve.log"
    with log.open("w") as stderr:
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=stderr, text=True, env=env)
    try:
        ready, _, _ = select.select([process.stdout], [], [], 60)
        line = process.stdout.readline() if ready else ""
        assert "listening on ws://127.0.0.1:" in line, (line, log.read_text())
        port = int(line.split("ws://127.0.0.1:")[1].split()[0])
        assert healthz(port)[0] == 200
        with pytest.raises(InvalidStatus):
            WebsocketClientPolicy(host="127.0.0.1", port=port)
        meta = WebsocketClientPolicy(host="127.0.0.1", port=port, api_key=API_KEY).get_server_metadata()
        assert meta["server"] == "enfold" and meta["api_key_required"]
        process.send_signal(signal.SIGTERM)
        assert process.wait(30) == 0
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
