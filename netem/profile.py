"""Channel profile files (TOML).

```toml
name = "urban-short-range"        # optional; default: the file's stem

[model]                           # every key optional; defaults: paper-delay-drop
delay = true                      # size + log-normal delay on/off
k_ms_per_byte = 0.0197
lognormal_mu = 3.135              # ln X ~ N(mu, sigma^2), X in ms
lognormal_sigma = 0.182
drop = true                       # random drops on/off
drop_classes = [[400, 0.0], [900, 0.08], [inf, 0.10]]   # [max_bytes, p_drop]; last max_bytes = inf
range_m = 300.0                   # inf: unlimited

[[link]]                          # any model key, for links matching both globs ("*" = any)
sender = "iv_0"
receiver = "*"
range_m = 150.0
```

Where several `[[link]]` tables match a link, the more specific one (fewer `*` sides) wins,
then the later one. Unknown keys and bad values raise ProfileError naming the file and key.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any

from netem.params import ChannelParams, LinkOverride, validate_param

# TOML key -> ChannelParams field
MODEL_KEYS = {
    "delay": "delay_enabled",
    "k_ms_per_byte": "k_ms_per_byte",
    "lognormal_mu": "lognormal_mu",
    "lognormal_sigma": "lognormal_sigma",
    "drop": "drop_enabled",
    "drop_classes": "drop_classes",
    "range_m": "range_m",
}
TOP_KEYS = ("name", "model", "link")


class ProfileError(ValueError):
    """A channel profile file that cannot be used; the message names the file and the key."""


@dataclasses.dataclass(frozen=True)
class ChannelProfile:
    name: str
    params: ChannelParams
    links: tuple[LinkOverride, ...]


def _fields(table: dict[str, Any], where: str, allowed_extra: tuple[str, ...] = ()) -> dict[str, Any]:
    """ChannelParams fields of one table, each validated; `where` names the table in messages."""
    fields: dict[str, Any] = {}
    for key, value in table.items():
        if key in allowed_extra:
            continue
        if key not in MODEL_KEYS:
            allowed = ", ".join((*allowed_extra, *MODEL_KEYS))
            raise ProfileError(f"{where}: unknown key {key!r}; allowed: {allowed}")
        try:
            fields[MODEL_KEYS[key]] = validate_param(MODEL_KEYS[key], value)
        except ValueError as error:
            raise ProfileError(f"{where}.{key}: {error}") from None
    return fields


def parse_profile(data: dict[str, Any], source: str, default_name: str = "profile") -> ChannelProfile:
    """A profile from parsed TOML; `source` (the file) prefixes every error message."""
    unknown = sorted(set(data) - set(TOP_KEYS))
    if unknown:
        raise ProfileError(f"{source}: unknown top-level key(s) {', '.join(map(repr, unknown))}; allowed: {', '.join(TOP_KEYS)}")
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise ProfileError(f"{source}: name: must be a non-empty string, got {name!r}")
    model = data.get("model", {})
    if not isinstance(model, dict):
        raise ProfileError(f"{source}: model: must be a table ([model]), got {type(model).__name__}")
    params = ChannelParams(**_fields(model, f"{source}: [model]"))
    links_data = data.get("link", [])
    if not isinstance(links_data, list) or not all(isinstance(item, dict) for item in links_data):
        raise ProfileError(f"{source}: link: must be an array of tables ([[link]])")
    links = []
    for index, table in enumerate(links_data):
        where = f"{source}: [[link]] #{index + 1}"
        for side in ("sender", "receiver"):
            value = table.get(side)
            if not isinstance(value, str) or not value:
                raise ProfileError(f"{where}.{side}: required, a vehicle id or a glob such as '*', got {value!r}")
        overrides = _fields(table, where, allowed_extra=("sender", "receiver"))
        if not overrides:
            raise ProfileError(f"{where}: overrides nothing; give at least one of {', '.join(MODEL_KEYS)}")
        try:  # checks the combination (every field is valid on its own already)
            dataclasses.replace(params, **overrides)
        except ValueError as error:
            raise ProfileError(f"{where}: {error}") from None
        links.append(LinkOverride(table["sender"], table["receiver"], overrides))
    return ChannelProfile(name=name, params=params, links=tuple(links))


def load_profile(path: str | Path) -> ChannelProfile:
    """Read and check a TOML channel profile file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ProfileError(f"{path}: channel profile file not found") from None
    except OSError as error:
        raise ProfileError(f"{path}: cannot read channel profile file: {error}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ProfileError(f"{path}: not valid TOML: {error}") from None
    return parse_profile(data, str(path), default_name=path.stem)
