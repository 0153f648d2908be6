"""The lock file agrees with pyproject.toml, and README's set-up and .ci/run install with it."""

from __future__ import annotations

import pathlib
import re
import tomllib

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

REPO = pathlib.Path(__file__).resolve().parents[1]
LOCK = REPO / "requirements.lock"


def _pins() -> dict[str, Version]:
    pins: dict[str, Version] = {}
    for n, line in enumerate(LOCK.read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        m = re.fullmatch(r"([A-Za-z0-9_.\-]+)==([^\s;]+)", line.strip())
        assert m, f"requirements.lock:{n}: expected NAME==VERSION, found {line!r}"
        name = canonicalize_name(m.group(1))
        assert name not in pins, f"requirements.lock:{n}: {name} pinned twice"
        pins[name] = Version(m.group(2))
    return pins


def test_lock_pins_every_dependency_inside_its_range():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    pins = _pins()
    assert "ftp1-jax" not in pins and "pip" in pins
    requirements = [
        Requirement(r) for r in [*project["dependencies"], *project["optional-dependencies"]["dev"]]
    ]
    assert len(requirements) >= 15
    for req in requirements:
        name = canonicalize_name(req.name)
        assert name in pins, f"{req} (pyproject.toml) is not pinned in requirements.lock"
        assert req.specifier.contains(pins[name], prereleases=True), (
            f"requirements.lock pins {name}=={pins[name]}, outside pyproject.toml's {req}"
        )


def test_readme_setup_and_ci_install_with_the_lock():
    readme = (REPO / "README.md").read_text()
    setup = readme.split("## Set up", 1)[1].split("```bash", 1)[1].split("```", 1)[0]
    assert 'pip install -c requirements.lock -e ".[dev]"' in setup
    assert "pip freeze --all --exclude-editable > requirements.lock" in readme
    ci = (REPO / ".ci" / "run").read_text()
    assert 'python -m pip install -c requirements.lock -e ".[dev]"' in ci
    assert "\npython -m pytest -q\n" in ci and "python -m pytest -q" in readme
    assert "-c requirements.lock" in ci.split("pip wheel", 1)[1]
