"""Loading a pretrained component from a local directory, after checking that it is the preset's architecture."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any


def read_config_json(path: Path, what: str, expected: str) -> dict[str, Any]:
    """`path/config.json` as a dict; a missing or malformed file is an error naming it and what was expected."""
    config_file = path / "config.json"
    if not config_file.is_file():
        raise FileNotFoundError(f"{what} weights: {path} has no config.json (expected {expected})")
    try:
        return json.loads(config_file.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{what} weights: {config_file} is not valid JSON ({err})") from err


def load_checked(
    model_class: Any,
    path: str | Path,
    *,
    what: str,
    expected: Mapping[str, Any],
    subfolder: str | None = None,
    fields: Mapping[str, str] | None = None,
    **load_kwargs: Any,
) -> Any:
    """`model_class.from_pretrained(path)` once the directory's config.json agrees with `expected`.

    `subfolder` is where the component sits inside a pipeline directory (e.g. "transformer", "vae"); `fields` names
    the Enfold config field behind each checked key (e.g. "num_hidden_layers" -> "encoder.num_layers"), so that an
    error says which field of the config to change.
    """
    fields = fields or {}
    path = Path(path).expanduser()
    if subfolder and (path / subfolder / "config.json").is_file():
        path = path / subfolder
    found = read_config_json(path, what, f"a {model_class.__name__} directory")
    wrong = [
        f"{k}={found.get(k)!r} ({fields.get(k, 'the config')} = {_plain(v)!r})"
        for k, v in expected.items()
        if _plain(found.get(k)) != _plain(v)
    ]
    if wrong:
        raise ValueError(f"{what} weights at {path} do not fit the config: " + ", ".join(wrong))
    try:
        return model_class.from_pretrained(path, **load_kwargs)
    except (RuntimeError, ValueError, OSError) as err:
        raise ValueError(f"{what} weights at {path} could not be loaded: {err}") from err


def _plain(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value
