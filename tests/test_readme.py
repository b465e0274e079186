"""The guide cannot drift from the code: every command line README.md shows parses (te-planner and the module
entry points by the real argument parser, Make targets by ``make -n``), and every docs/ page it links exists."""

from __future__ import annotations

import re
import shlex
import subprocess
from pathlib import Path

import pytest

from nuplan_te_planner.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _commands():
    """Every shell command of README's bash blocks: continuations joined, comments and env assignments dropped."""
    for block in re.findall(r"```bash\n(.*?)```", README, flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():
            for part in line.split("&&"):
                command = part.split(" #")[0].strip()
                if command and not command.startswith("#"):
                    yield command


def _words(command):
    words = shlex.split(command)
    while words and re.match(r"^[A-Z_]+=", words[0]):  # VAR=value prefixes
        words.pop(0)
    return words


COMMANDS = list(_commands())


def test_the_readme_shows_the_main_commands():
    firsts = {_words(c)[0] for c in COMMANDS if _words(c)}
    assert {"make", "te-planner", "torchrun", "pip", "git", "python"} <= firsts
    assert len(README.splitlines()) <= 260


@pytest.mark.parametrize("command", [c for c in COMMANDS if "te-planner" in c or "nuplan_te_planner.cli" in c])
def test_every_te_planner_command_in_the_readme_parses(command):
    words = _words(command)
    if "nuplan_te_planner.cli" in words:  # torchrun ... -m nuplan_te_planner.cli <args>
        words = words[words.index("nuplan_te_planner.cli") + 1 :]
    else:
        words = words[words.index("te-planner") + 1 :]
    words = [w.replace("<filter>", "test14_random") for w in words]
    build_parser().parse_args(words)  # exits (fails the test) on an unknown subcommand or option


@pytest.mark.parametrize("target", sorted({w for c in COMMANDS for w in _words(c)[1:2] if _words(c)[0] == "make"}))
def test_every_make_target_in_the_readme_exists(target):
    done = subprocess.run(["make", "-n", target], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_every_page_the_readme_links_exists():
    links = re.findall(r"\]\(((?:docs|checkpoints)/[^)#]+)", README)
    assert links
    for link in links:
        assert (ROOT / link).is_file(), link
