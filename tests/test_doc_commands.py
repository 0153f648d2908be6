"""Every command README.md and docs/*.md show (`python scripts/X.py ...`, `python -m ftp1_jax.X ...`) is checked
against the argument parser it would reach, without running the command: a renamed flag, subcommand, choice or
training config fails here.

Notation the docs use and this check understands: `[...]` optional parts, `a | b` or `a\\|b` alternatives,
`{a,b}` a choice of subcommands, `...` repetition, `# comment`, a trailing `&`, `\\` line continuation, and
placeholders in capitals (`NAME`, `DIR`, `PRED.npz`, `--FIELD=VALUE`). Flags are looked up in the parser
(argparse, or the training config schema for scripts/train.py), literal values are checked against the
flag's choices and type, and a command with nothing left to fill in is parsed for real.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib
import importlib.util
import io
import pathlib
import re
import shlex
from collections.abc import Callable

import pytest

from ftp1_jax.training import config as _config

REPO = pathlib.Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
COMMAND = re.compile(r"(?:python3?\s+)?(scripts/\w+\.py|-m\s+ftp1_jax(?:\.\w+)+)(.*)")
PLACEHOLDER = re.compile(r"^[A-Z][A-Z0-9_]*(\.[A-Za-z0-9]+)?$")


@dataclasses.dataclass(frozen=True)
class DocCommand:
    where: str  # file:line
    target: str  # "scripts/x.py" or "ftp1_jax.tools.x"
    text: str  # the arguments as written
    complete: bool  # a command line to type (a code line, or a span starting with `python`), not a mention

    def __str__(self) -> str:
        return f"{self.where}: {self.target} {self.text}".strip()


def _fragments(path: pathlib.Path) -> list[tuple[int, str, bool]]:
    """(line number, text, fenced) of every fenced code line (continuations joined) and inline code span (a
    span may run over a line break inside a paragraph)."""
    out: list[tuple[int, str, bool]] = []
    fenced, pending, start = False, "", 0
    prose: list[tuple[int, str]] = []

    def flush_prose() -> None:
        if prose:
            first, text = prose[0][0], "\n".join(line for _, line in prose)
            for m in re.finditer(r"`([^`]+)`", text):
                out.append((first + text.count("\n", 0, m.start()), m.group(1).replace("\n", " "), False))
            prose.clear()

    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.lstrip().startswith("```"):
            flush_prose()
            fenced = not fenced
            continue
        if fenced:
            if not pending:
                start = n
            if line.rstrip().endswith("\\"):
                pending += line.rstrip()[:-1] + " "
                continue
            out.append((start, pending + line, True))
            pending = ""
        elif line.strip():
            prose.append((n, line))
        else:
            flush_prose()
    flush_prose()
    return out


def doc_commands() -> list[DocCommand]:
    """The commands shown in README.md and docs/*.md."""
    found = []
    for path in DOCS:
        for n, text, fenced in _fragments(path):
            for m in COMMAND.finditer(text):
                target = m.group(1)
                target = target if target.startswith("scripts/") else target.split()[-1]
                complete = fenced or m.group(0).startswith("python")
                found.append(DocCommand(f"{path.relative_to(REPO)}:{n}", target, m.group(2), complete))
    return found


def _tokens(text: str) -> tuple[list[str], bool]:
    """Argument tokens with the notation removed, and whether the command has no placeholder or option."""
    text = re.sub(r"(^|\s)#.*$", "", text.replace("\\|", "|")).strip()
    text = re.sub(r"\s&$", "", text)
    literal = not re.search(r"[\[\]|{}]|\.\.\.", text)
    tokens = []
    for tok in shlex.split(text):
        tok = tok.strip("[]")
        if tok in ("", "|", "...", "&"):
            continue
        tokens.append(tok)
        if any(PLACEHOLDER.match(v) for v in _alternatives(tok.partition("=")[2] or tok)):
            literal = False
    return tokens, literal


def _alternatives(value: str) -> list[str]:
    if value.startswith("{") and value.endswith("}"):
        return value[1:-1].split(",")
    return value.split("|")


def _is_placeholder_flag(token: str) -> bool:
    return bool(PLACEHOLDER.match(token.lstrip("-").partition("=")[0]))


# ------------------------------------------------------------------------------------------------------
# argparse targets


class _Captured(Exception):
    def __init__(self, parser: argparse.ArgumentParser):
        self.parser = parser


def _main_of(target: str) -> Callable:
    if target.startswith("scripts/"):
        path = REPO / target
        assert path.is_file(), f"{target} does not exist"
        spec = importlib.util.spec_from_file_location(f"doc_cmd_{path.stem}", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module.run if path.stem == "train" else module.main
    return importlib.import_module(target).main


def _parser_of(main: Callable, monkeypatch: pytest.MonkeyPatch) -> argparse.ArgumentParser:
    """The parser `main` builds, taken at its parse_args call (nothing after it runs)."""

    def capture(self, args=None, namespace=None):
        raise _Captured(self)

    with monkeypatch.context() as m:
        m.setattr(argparse.ArgumentParser, "parse_args", capture)
        try:
            main([])
        except _Captured as got:
            return got.parser
    raise AssertionError(f"{main} never called ArgumentParser.parse_args")


def _check_value(action: argparse.Action, value: str, cmd: DocCommand) -> None:
    for alt in _alternatives(value):
        if PLACEHOLDER.match(alt):
            continue
        if action.choices is not None:
            assert alt in action.choices, (
                f"{cmd}: {alt!r} is not one of {list(action.choices)} ({action.dest})"
            )
        elif callable(action.type):
            try:
                action.type(alt)
            except (TypeError, ValueError, argparse.ArgumentTypeError) as err:
                raise AssertionError(f"{cmd}: {alt!r} is not a valid {action.dest} ({err})") from err


def _check_argparse(parser: argparse.ArgumentParser, tokens: list[str], cmd: DocCommand) -> None:
    options = parser._option_string_actions
    positionals = [a for a in parser._actions if not a.option_strings]
    i, k = 0, 0
    while i < len(tokens):
        tok = tokens[i]
        i += 1
        if tok.startswith("-"):
            if _is_placeholder_flag(tok):
                continue
            name, eq, value = tok.partition("=")
            assert name in options, f"{cmd}: {name} is not an option of {parser.prog} ({sorted(options)})"
            action = options[name]
            if action.nargs == 0:
                assert not eq, f"{cmd}: {name} takes no value"
                continue
            if not eq:
                if i == len(tokens) or tokens[i].startswith("--"):
                    assert not cmd.complete, f"{cmd}: {name} needs a value"
                    continue
                value, i = tokens[i], i + 1
            _check_value(action, value, cmd)
            continue
        assert k < len(positionals), f"{cmd}: unexpected argument {tok!r} for {parser.prog}"
        action = positionals[k]
        k += 1
        if isinstance(action, argparse._SubParsersAction):
            for sub in _alternatives(tok):
                assert sub in action.choices, f"{cmd}: {sub!r} is not a subcommand ({list(action.choices)})"
                _check_argparse(action.choices[sub], tokens[i:], cmd)
            return
        _check_value(action, tok, cmd)


# ------------------------------------------------------------------------------------------------------
# scripts/train.py: the training config schema


def _check_train(tokens: list[str], literal: bool, cmd: DocCommand) -> None:
    configs = _config.available_configs()
    for tok in tokens:
        assert tok.startswith("--"), f"{cmd}: {tok!r} is not an override (--field=value or --flag)"
        if _is_placeholder_flag(tok):
            continue
        name, eq, value = tok[2:].partition("=")
        if name in ("help", "config"):
            for alt in _alternatives(value) if name == "config" else ():
                assert PLACEHOLDER.match(alt) or alt in configs or alt.endswith(".toml"), (
                    f"{cmd}: no training config {alt!r} ({configs})"
                )
            continue
        try:
            tp = _config.field_type(name)
        except _config.ConfigError as err:
            raise AssertionError(f"{cmd}: {err}") from err
        assert eq or tp is bool, f"{cmd}: bare --{name}, but {name!r} is not a boolean field ({tp})"
    if literal and "--help" not in tokens:
        try:
            _config.parse_cli(tokens)
        except _config.ConfigError as err:
            raise AssertionError(f"{cmd}: {err}") from err


# ------------------------------------------------------------------------------------------------------

COMMANDS = doc_commands()


def test_the_docs_show_every_script_and_many_commands():
    targets = {c.target for c in COMMANDS}
    assert {f"scripts/{p.name}" for p in (REPO / "scripts").glob("*.py")} <= targets
    assert {"ftp1_jax.tools.param_count", "ftp1_jax.tools.parity", "ftp1_jax.tools.mixture_table"} <= targets
    assert len(COMMANDS) >= 30


@pytest.mark.parametrize("cmd", COMMANDS, ids=str)
def test_doc_command_matches_its_parser(cmd: DocCommand, monkeypatch):
    tokens, literal = _tokens(cmd.text)
    literal = literal and cmd.complete
    main = _main_of(cmd.target)
    if cmd.target == "scripts/train.py":
        _check_train(tokens, literal, cmd)
        return
    parser = _parser_of(main, monkeypatch)
    _check_argparse(parser, tokens, cmd)
    if literal:
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            try:
                parser.parse_args(tokens)
            except SystemExit as exit_:
                raise AssertionError(f"{cmd}: the parser refuses it: {err.getvalue().strip()}") from exit_


@pytest.mark.parametrize("target", sorted({c.target for c in COMMANDS}))
def test_help_of_every_documented_entry_point(target: str):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        try:
            status = _main_of(target)(["--help"])
        except SystemExit as exit_:
            status = exit_.code
    assert status == 0, target
    assert "usage" in out.getvalue().lower() or target == "scripts/train.py"
    if target == "ftp1_jax.tools.param_count":
        assert "pi05_base" in out.getvalue()  # the presets are found, wherever the package is installed
