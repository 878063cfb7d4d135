"""Which keys of a request feed which input of the policy (views, state, instruction, seed, episode start).

Two request layouts are accepted; a request holding the key ``"views"`` uses the first, any other the second:

- enfold-native: ``{"views": {view name: uint8 (H, W, 3)}, "state": (S,), "instruction": str, ["seed": int]}``,
  exactly what `ControlPolicy.infer` takes, plus ``"reset": true`` on an episode's first request;
- mapped (openpi-style flat keys), by an `ObservationMapping`. The default serves openpi's LIBERO clients unchanged:
  ``observation/image`` -> the preset's first view, ``observation/wrist_image`` -> its second view,
  ``observation/<view name>`` -> any further view, ``observation/state`` -> state, ``prompt`` -> instruction.

A key ``a/b`` that is not itself a key of the request is read as the nested path ``request["a"]["b"]``, for clients
that nest their images, as openpi's ALOHA layout does:
``--obs-map '{"views": {"images/cam_high": "front"}, "state": "state"}'``.
Either layout may carry a leading batch dimension on every array (and a list of instructions). Keys that the
mapping does not name are ignored, as openpi's own server ignores keys its transforms do not read.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

OPENPI_VIEW_KEYS = ("observation/image", "observation/wrist_image")
NATIVE_VIEWS, NATIVE_STATE, NATIVE_INSTRUCTION = "views", "state", "instruction"
MAX_SEED = 2**63 - 1
_MISSING = object()


class RequestError(ValueError):
    """A request the policy cannot answer; its text goes back to the client as it is."""


def _keys(request: Mapping) -> str:
    names = sorted(map(str, request))
    return repr(names[:20])[:-1] + (f", ... ({len(names)} keys)]" if len(names) > 20 else "]")


@dataclass(frozen=True)
class ObservationMapping:
    """Request keys of the mapped layout: ``views`` pairs (request key, view name), None for the default rule;
    ``state`` keys are concatenated in order (DROID sends joint and gripper positions apart); ``seed`` names an
    optional integer that restarts the action noise for that request (None: never read); ``reset`` names an
    optional boolean that starts an episode: the connection's state history is cleared before the request (None:
    never read; a new connection starts empty)."""

    views: tuple[tuple[str, str], ...] | None = None
    state: tuple[str, ...] = ("observation/state",)
    instruction: str = "prompt"
    seed: str | None = "seed"
    reset: str | None = "reset"

    def __post_init__(self) -> None:
        if self.views is not None:
            if not all(
                isinstance(p, tuple) and len(p) == 2 and all(isinstance(s, str) and s for s in p) for p in self.views
            ):
                raise ValueError(f"observation mapping: views must be (request key, view name) pairs, got {self.views}")
            keys = [k for k, _ in self.views]
            if len(set(keys)) != len(keys):
                raise ValueError(f"observation mapping: a request key feeds two views in {self.views}")
        if not self.state or not all(isinstance(k, str) and k for k in self.state):
            raise ValueError(f"observation mapping: state must be one or more request keys, got {self.state!r}")
        if not isinstance(self.instruction, str) or not self.instruction:
            raise ValueError(f"observation mapping: instruction must be a request key, got {self.instruction!r}")
        for name in ("seed", "reset"):
            key = getattr(self, name)
            if key is not None and (not isinstance(key, str) or not key):
                raise ValueError(f"observation mapping: {name} must be a request key or None, got {key!r}")
        optional = [k for k in (self.seed, self.reset) if k]
        roles = [*(k for k, _ in self.views or ()), *self.state, self.instruction, *optional]
        if NATIVE_VIEWS in roles:
            raise ValueError(f"observation mapping: {NATIVE_VIEWS!r} is reserved (it selects the native layout)")
        if len(set(roles)) != len(roles):
            raise ValueError(f"observation mapping: a request key has two roles in {roles}")

    # --- construction -------------------------------------------------------------------------------------------

    @classmethod
    def from_dict(cls, spec: Mapping[str, Any]) -> ObservationMapping:
        """From ``{"views": {key: view}, "state": key | [keys], "instruction": key, "seed": key | null, "reset": key |
        null}``; absent fields keep their defaults."""
        if not isinstance(spec, Mapping):
            raise ValueError(f"observation mapping must be a JSON object, got {type(spec).__name__}")
        unknown = set(spec) - {"views", "state", "instruction", "seed", "reset"}
        if unknown:
            raise ValueError(
                f"observation mapping: unknown fields {sorted(unknown)} (views, state, instruction, seed, reset)"
            )
        fields: dict[str, Any] = {}
        if "views" in spec:
            views = spec["views"]
            if views is not None and not isinstance(views, Mapping):
                raise ValueError("observation mapping: views must map request keys to view names")
            fields["views"] = None if views is None else tuple((str(k), v) for k, v in views.items())
        if "state" in spec:
            state = spec["state"]
            fields["state"] = (state,) if isinstance(state, str) else tuple(state) if isinstance(state, list) else state
        for name in ("instruction", "seed", "reset"):
            if name in spec:
                fields[name] = spec[name]
        return cls(**fields)

    @classmethod
    def from_json(cls, spec: str) -> ObservationMapping:
        """From a JSON object given inline or as the path of a JSON file (the ``--obs-map`` flag)."""
        text = spec
        if not spec.lstrip().startswith("{"):
            path = Path(spec)
            if not path.is_file():
                raise ValueError(f"observation mapping {spec!r} is neither a JSON object nor a file")
            text = path.read_text()
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise ValueError(f"observation mapping {spec!r}: not valid JSON ({err})") from err
        return cls.from_dict(data)

    def to_dict(self, view_names: Sequence[str] | None = None) -> dict[str, Any]:
        """The JSON form of `from_dict`; with ``view_names`` the default view rule is spelled out."""
        views = self.view_keys(view_names) if view_names is not None else self.views
        return {
            "views": None if views is None else dict(views),
            "state": list(self.state),
            "instruction": self.instruction,
            "seed": self.seed,
            "reset": self.reset,
        }

    def view_keys(self, view_names: Sequence[str]) -> tuple[tuple[str, str], ...]:
        """(request key, view name) for each of the model's views, checked against them."""
        if self.views is None:
            return tuple(
                (OPENPI_VIEW_KEYS[i] if i < len(OPENPI_VIEW_KEYS) else f"observation/{name}", name)
                for i, name in enumerate(view_names)
            )
        mapped = [name for _, name in self.views]
        unknown = sorted(set(mapped) - set(view_names))
        absent = sorted(set(view_names) - set(mapped))
        if unknown or absent or len(set(mapped)) != len(mapped):
            raise ValueError(
                f"observation mapping: views {self.views} must name each of the model's views {list(view_names)} "
                f"once (unknown {unknown}, absent {absent})"
            )
        return self.views

    # --- requests -----------------------------------------------------------------------------------------------

    def observation(
        self, request: Any, view_shapes: Mapping[str, tuple[int, int]]
    ) -> tuple[dict[str, Any], int | None]:
        """The `ControlPolicy` observation of one request and its optional seed; `RequestError` names what is wrong."""
        if not isinstance(request, Mapping):
            raise RequestError(f"the request must be a msgpack map of key -> value, got {type(request).__name__}")
        if NATIVE_VIEWS in request:
            raw_views = request[NATIVE_VIEWS]
            if not isinstance(raw_views, Mapping):
                raise RequestError(f"{NATIVE_VIEWS!r} must map view names to images, got {type(raw_views).__name__}")
            unknown = sorted(set(map(str, raw_views)) - set(view_shapes))
            if unknown:
                raise RequestError(
                    f"{NATIVE_VIEWS!r} holds unknown views {unknown}; the model's are {list(view_shapes)}"
                )
            pairs = [(name, name) for name in view_shapes]
            source, where = raw_views, f"{NATIVE_VIEWS}/"
            state_keys, instruction_key = (NATIVE_STATE,), NATIVE_INSTRUCTION
        else:
            pairs = list(self.view_keys(list(view_shapes)))
            source, where = request, ""
            state_keys, instruction_key = self.state, self.instruction
        views = {}
        for key, name in pairs:
            value = _lookup(source, key)
            if value is _MISSING:
                raise RequestError(f"the request lacks {where}{key!r} (view {name!r}); it has {_keys(source)}")
            views[name] = _image(value, f"{where}{key}", name, view_shapes[name])
        found = {key: _lookup(request, key) for key in (*state_keys, instruction_key)}
        for key, value in found.items():
            if value is _MISSING:
                raise RequestError(f"the request lacks {key!r}; it has {_keys(request)}")
        observation = {
            "views": views,
            "state": _state({k: found[k] for k in state_keys}),
            "instruction": _instruction(found[instruction_key], instruction_key),
        }
        return observation, self._seed(request)

    def starts_episode(self, request: Mapping) -> bool:
        """Whether the request's ``reset`` key says an episode starts with it (absent: it does not)."""
        value = _MISSING if self.reset is None else _lookup(request, self.reset)
        if value is _MISSING:
            return False
        if isinstance(value, np.ndarray) and value.ndim == 0:
            value = value[()]
        if not isinstance(value, (bool, np.bool_)):
            raise RequestError(f"{self.reset!r} must be a boolean (true: an episode starts), got {value!r}"[:200])
        return bool(value)

    def _seed(self, request: Mapping) -> int | None:
        seed = _MISSING if self.seed is None else _lookup(request, self.seed)
        if seed is _MISSING:
            return None
        if isinstance(seed, np.ndarray) and seed.ndim == 0:
            seed = seed[()]
        if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or not 0 <= seed <= MAX_SEED:
            raise RequestError(f"{self.seed!r} must be an integer in [0, 2**63), got {seed!r}"[:200])
        return int(seed)


def _image(value: Any, key: str, view: str, shape: tuple[int, int]) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise RequestError(f"{key!r} (view {view!r}) must be a NumPy uint8 image array, got {type(value).__name__}")
    if value.dtype != np.uint8:
        raise RequestError(f"{key!r} (view {view!r}) must be uint8 (H, W, 3), got dtype {value.dtype}")
    if value.ndim not in (3, 4) or value.shape[-1] != 3 or 0 in value.shape:
        raise RequestError(
            f"{key!r} (view {view!r}) must be an (H, W, 3) image (or (B, H, W, 3)), got shape {value.shape}; the "
            f"view is {shape[0]}x{shape[1]}, other sizes are fitted to it as in training"
        )
    return value


def _lookup(request: Mapping, key: str) -> Any:
    """``request[key]``, else the nested path ``a/b`` (``request["a"]["b"]``); `_MISSING` when neither exists."""
    if key in request:
        return request[key]
    node: Any = request
    for part in key.split("/"):
        if not isinstance(node, Mapping) or part not in node:
            return _MISSING
        node = node[part]
    return node


def _state(values: Mapping[str, Any]) -> np.ndarray:
    parts = []
    keys = list(values)
    for key, value in values.items():
        if isinstance(value, (list, tuple, int, float)) and not isinstance(value, bool):
            try:
                value = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError) as err:
                raise RequestError(f"{key!r} must be a numeric array, got a list that is not one ({err})") from err
        if isinstance(value, np.generic):
            value = np.asarray(value)
        if not isinstance(value, np.ndarray) or value.dtype.kind not in "fiu":
            got = value.dtype if isinstance(value, np.ndarray) else type(value).__name__
            raise RequestError(f"{key!r} must be a numeric (float or integer) array, got {got}")
        if value.ndim > 2:
            raise RequestError(f"{key!r} must have shape (S,) or (B, S), got {value.shape}")
        parts.append(np.atleast_1d(value))
    if len(parts) == 1:
        return parts[0]
    try:
        return np.concatenate(parts, axis=-1)
    except ValueError as err:
        shapes = {k: p.shape for k, p in zip(keys, parts, strict=True)}
        raise RequestError(f"state keys {shapes} cannot be concatenated ({err})") from err


def _instruction(value: Any, key: str) -> str | list[str]:
    if isinstance(value, str):
        return value
    if isinstance(value, (list, tuple)) and value and all(isinstance(s, str) for s in value):
        return list(value)
    raise RequestError(f"{key!r} must be a string (or a list of strings for a batch), got {type(value).__name__}")
