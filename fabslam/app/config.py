"""The configuration file of the commands: one section per command, each the command's
frozen config dataclass (`fabslam.core.config` does the conversion and the checks).

    run:       RunConfig       (`fabslam run`, `fabslam merge`)
    places:    PlacesConfig    (`fabslam places`)
    optimize:  OptimizeConfig  (`fabslam optimize`)

`fabslam config --dump` prints `dump_defaults()`; every report stores its command's resolved
section under "config", which `--config` reads back.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any

from fabslam.core.config import dump_yaml, load_config, read_sections

# Section name -> "module:class" of the defaults of the command(s) reading it. Imported when
# asked for: `fabslam optimize --config` then imports the optimiser only, not the VO, the
# readers and matplotlib that `run` and `places` need.
DEFAULT_CLASSES: dict[str, str] = {
    "run": "fabslam.app.pipeline:RunConfig",
    "places": "fabslam.app.places:PlacesConfig",
    "optimize": "backend.graph.optimize:OptimizeConfig",
}
SECTIONS = tuple(DEFAULT_CLASSES)


def default_config(section: str) -> Any:
    """The default configuration of a section (e.g. `RunConfig()` for "run")."""
    module, name = DEFAULT_CLASSES[section].split(":")
    return getattr(importlib.import_module(module), name)()


def command_config(section: str, path: str | PathLike[str] | None = None) -> Any:
    """The defaults of `section` with a configuration file's section applied, if a file is
    given.

    Raises:
        ConfigError: naming the file and the key path.
    """
    return load_config(path, section, default_config(section), SECTIONS)


def dump_defaults(sections: Sequence[str] = SECTIONS) -> str:
    """YAML of the default configuration of `sections`, which loads back to the defaults."""
    return dump_yaml({name: default_config(name) for name in sections})


@dataclass(frozen=True)
class ConfigCheck:
    """A configuration file that `check_file` found valid (the JSON `fabslam config --check`
    prints, `as_dict`).

    Attributes:
        config: the file.
        sections: the sections it sets (of those checked), in `SECTIONS` order.
    """

    config: Path
    sections: tuple[str, ...]

    def as_dict(self) -> dict[str, Any]:
        return {"config": str(self.config), "sections": list(self.sections)}


def check_file(path: str | PathLike[str], section: str | None = None) -> ConfigCheck:
    """Validate a configuration file (every section, or only `section`).

    Returns:
        The file and the names of the sections it sets (`ConfigCheck`).

    Raises:
        ConfigError: naming the file and the key path.
    """
    present = read_sections(path, SECTIONS)
    names = [s for s in SECTIONS if s in present and section in (None, s)]
    for name in names:
        command_config(name, path)
    return ConfigCheck(Path(path), tuple(names))
