"""Every command README.md shows in a fenced block is one that parses as written (and each radocc
subcommand's --help runs); every name its Python blocks import exists; `make` targets exist."""
import re
import shlex
from pathlib import Path

import pytest

from radocc.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", README, flags=re.S)


def _commands() -> list[list[str]]:
    out = []
    for block in _blocks("bash"):
        text = block.replace("\\\n", " ")
        for line in text.splitlines():
            words = shlex.split(line, comments=True)
            if words:
                out.append(words)
    return out


COMMANDS = _commands()


def test_the_readme_shows_the_two_setup_commands_and_stays_short():
    assert ["make", "demo"] in COMMANDS and ["make", "test"] in COMMANDS
    assert len(README.splitlines()) <= 250


@pytest.mark.parametrize("words", [w for w in COMMANDS if w[0] == "make"], ids=lambda w: " ".join(w))
def test_make_targets_exist(words):
    makefile = (ROOT / "Makefile").read_text()
    for target in words[1:]:
        assert re.search(rf"^{re.escape(target)}:", makefile, flags=re.M), target


@pytest.mark.parametrize("words", [w for w in COMMANDS if w[0] == "radocc"], ids=lambda w: " ".join(w[:2]))
def test_radocc_commands_parse_as_written(words):
    args = build_parser().parse_args(words[1:])  # argparse exits on an unknown flag or a bad choice
    assert args.command == words[1]
    for w in words:
        if w.startswith("configs/"):
            assert (ROOT / w).exists(), w


@pytest.mark.parametrize("sub", sorted({w[1] for w in COMMANDS if w[0] == "radocc"}))
def test_radocc_subcommand_help_runs(sub, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([sub, "--help"])
    assert exit_.value.code == 0 and f"radocc {sub}" in capsys.readouterr().out


def test_every_command_is_recognised():
    assert {w[0] for w in COMMANDS} <= {"make", "radocc"}


def test_python_blocks_import_what_they_use():
    imports = [line for block in _blocks("python") for line in block.splitlines() if line.startswith("from radocc")]
    assert imports
    for line in imports:
        exec(line, {})  # an ImportError names the missing name
