"""Named TOML presets in a ``configs/`` folder: the one loader of model presets, robot layouts and training configs.

A preset is ``<folder>/<name>.toml``, or a TOML file given by path (a name ending in ``.toml``). It may set
``base = "<other>"`` and then states only what differs: the base chain is resolved first and the file is merged
over it **deeply** (a table merges key by key, any other value, lists included, replaces). The training configs
rely on the deep merge (``[model]`` / ``[schedule]`` tables that override a few keys of their base's); every model
preset and robot layout resolves to the same values under it as under a plain top-level update
(``tests/shared/test_presets.py`` checks each named one). A ``base`` name is looked up in the folder, a ``base``
path beside the file that names it. A miss names the folder, a close match and every preset there.
"""

from __future__ import annotations

import difflib
import pathlib
import tomllib
from collections.abc import Mapping
from typing import Any


class PresetError(ValueError):
    """A preset that is missing, not valid TOML, or part of a ``base`` cycle."""


def preset_names(folder: pathlib.Path) -> list[str]:
    """The preset names (file stems) in ``folder``, sorted."""
    return sorted(p.stem for p in pathlib.Path(folder).glob("*.toml"))


def is_preset_path(name: str) -> bool:
    """True when ``name`` is a TOML file (``my_robot.toml``, ``configs/x.toml``) rather than a name in a folder."""
    return name.endswith(".toml")


def preset_name(name: str) -> str:
    """The preset's name: the file stem for a path, else ``name`` itself."""
    return pathlib.Path(name).stem if is_preset_path(name) else name


def deep_merge(base: Mapping[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    """``top`` over ``base``: where both hold a table the tables merge key by key; any other value replaces."""
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def preset_path(folder: pathlib.Path, name: str, kind: str) -> pathlib.Path:
    """The file of preset ``name`` (a name in ``folder`` or a ``.toml`` path); a miss is a PresetError."""
    if is_preset_path(name):
        path = pathlib.Path(name)
        if not path.is_file():
            raise PresetError(
                f"{kind} file {path} does not exist (a path given as a {kind} must be a TOML file)"
            )
        return path
    path = pathlib.Path(folder) / f"{name}.toml"
    if not path.is_file():
        names = preset_names(folder)
        close = difflib.get_close_matches(name, names, n=1)
        raise PresetError(
            f"no {kind} named {name!r} in {folder} (have: {', '.join(names)})."
            + (f" Did you mean {close[0]!r}?" if close else "")
        )
    return path


def load_preset(folder: pathlib.Path, name: str, kind: str) -> dict[str, Any]:
    """The tables of preset ``name`` merged over its ``base`` chain (module docstring); ``base`` is consumed.

    ``kind`` names the preset in errors ("model config", "robot layout", "training config")."""
    return _load_chain(pathlib.Path(folder), name, kind, ())


def _load_chain(folder: pathlib.Path, name: str, kind: str, seen: tuple[str, ...]) -> dict[str, Any]:
    if name in seen:
        raise PresetError(f"{kind} inheritance cycle: {' -> '.join((*seen, name))}")
    path = preset_path(folder, name, kind)
    with path.open("rb") as f:
        try:
            raw = tomllib.load(f)
        except tomllib.TOMLDecodeError as err:
            raise PresetError(f"{path}: invalid TOML ({err})") from err
    base = raw.pop("base", None)
    if base is None:
        return raw
    if not isinstance(base, str):
        raise PresetError(f"{path}: base must be a preset name or a .toml path, found {base!r}")
    if is_preset_path(base) and not pathlib.Path(base).is_absolute():
        base = str(path.parent / base)  # a file's base file sits beside it
    return deep_merge(_load_chain(folder, base, kind, (*seen, name)), raw)
