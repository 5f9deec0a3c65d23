"""Training configs from mappings (YAML `--config` files, CLI overrides): one checked constructor."""
from __future__ import annotations

from dataclasses import fields

from momentba_plugin.errors import ConfigError


def config_from_mapping(cls, values: dict, source: str):
    """cls(**values) for a dataclass `cls`; a key it does not have is a ConfigError naming `source`
    (the file, or what the values came from) and the known keys."""
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ConfigError(f"{source}: unknown keys {unknown} (known: {sorted(known)})")
    return cls(**values)
