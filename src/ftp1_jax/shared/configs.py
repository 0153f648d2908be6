"""Where the named configs live: the one locator every module uses.

The configs ship inside the package as ``ftp1_jax/configs/<kind>/`` (in a source checkout that folder is a
symlink to the repository's ``configs/``; a wheel or ``pip install .`` copies the files), found through
``importlib.resources``. ``$FTP1_CONFIG_DIR`` points at a user's own folder laid out the same way: each
``<kind>/`` subfolder it has replaces the packaged one, and a kind it lacks is taken from the package.
"""

from __future__ import annotations

import importlib.resources
import os
import pathlib

ENV_VAR = "FTP1_CONFIG_DIR"
# data: mixtures (JSON); models: model presets; robots: robot layouts; sensors: tactile sensor registry
# (JSON); train: named training configs (TOML).
KINDS = ("data", "models", "robots", "sensors", "train")


def packaged_config_root() -> pathlib.Path:
    """The ``configs`` folder shipped inside the ``ftp1_jax`` package."""
    root = importlib.resources.files("ftp1_jax") / "configs"
    path = pathlib.Path(str(root))
    if not path.is_dir():
        raise FileNotFoundError(
            f"the ftp1_jax package has no configs folder at {path}: the install is incomplete (a wheel "
            f"ships ftp1_jax/configs/; a source checkout has src/ftp1_jax/configs -> ../../configs). Set "
            f"{ENV_VAR} to a folder with {', '.join(k + '/' for k in KINDS)} instead"
        )
    return path


def config_dir(kind: str) -> pathlib.Path:
    """The folder of ``kind`` configs (one of ``KINDS``): ``$FTP1_CONFIG_DIR/<kind>`` when that variable is set
    and the subfolder exists, else the packaged ``ftp1_jax/configs/<kind>``."""
    if kind not in KINDS:
        raise ValueError(f"config kind must be one of {KINDS}, found {kind!r}")
    override = os.environ.get(ENV_VAR, "")
    if override:
        root = pathlib.Path(override)
        if not root.is_dir():
            raise FileNotFoundError(f"${ENV_VAR}={override}: not a directory")
        present = [k for k in KINDS if (root / k).is_dir()]
        if not present:
            raise FileNotFoundError(
                f"${ENV_VAR}={override}: holds none of the config folders {', '.join(k + '/' for k in KINDS)}"
            )
        if kind in present:
            return root / kind
    return packaged_config_root() / kind
