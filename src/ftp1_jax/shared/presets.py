"""Named TOML presets in a ``configs/`` folder, looked up by name with a "did you mean" on a miss."""

from __future__ import annotations

import difflib
import pathlib
import tomllib


def preset_names(folder: pathlib.Path) -> list[str]:
    """The preset names (file stems) in ``folder``, sorted."""
    return sorted(p.stem for p in folder.glob("*.toml"))


def load_preset(folder: pathlib.Path, name: str, kind: str) -> dict:
    """The parsed ``folder/<name>.toml``; a missing name is a ValueError naming ``kind``, a close match and all names."""
    path = folder / f"{name}.toml"
    if not path.is_file():
        names = preset_names(folder)
        hint = difflib.get_close_matches(name, names, n=1)
        raise ValueError(
            f"no {kind} named {name!r} in {folder}"
            + (f"; did you mean {hint[0]!r}?" if hint else "")
            + f"; known: {names}"
        )
    with path.open("rb") as f:
        return tomllib.load(f)
