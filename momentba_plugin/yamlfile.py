"""Reading a YAML file with an error that names the file: the one reader behind camera.yaml,
VO configs, experiment files, tau calibrations, training configs and EuRoC's sensor.yaml."""
from __future__ import annotations

from pathlib import Path

from momentba_plugin.errors import ConfigError


def read_yaml(path, what: str, *, error=ConfigError, mapping: bool = False, opencv: bool = False):
    """The parsed content of the YAML file `path`.

    what: what the file is, for messages ("camera file", "config file", ...). error: the
    MomentBAError subclass raised (ConfigError for settings, DatasetError for a dataset's own
    files). mapping: require a top-level mapping. opencv: drop OpenCV's '%YAML:1.0' directive
    line, which pyyaml rejects (EuRoC's sensor.yaml).
    """
    import yaml

    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise error(f"{p}: cannot read the {what} ({exc.strerror or exc})") from None
    if opencv:
        text = "\n".join(line for line in text.splitlines() if not line.startswith("%YAML"))
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise error(f"{p}: the {what} is not valid YAML ({exc})") from None
    if mapping and not isinstance(data, dict):
        raise error(f"{p}: the {what} is not a YAML mapping (got {type(data).__name__})")
    return data
