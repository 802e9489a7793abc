"""The commands' synopses in README.md and docs/design.md 3.1 list exactly the options each parser takes."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from colmap_autocal_cli.main import build_parser

ROOT = Path(__file__).resolve().parents[1]
OPTION = re.compile(r"(?<![\w-])--[a-z][a-z-]*")


def parser_options() -> dict[str, set[str]]:
    """Every subcommand's long options (without --help)."""
    subparsers = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return {
        name: {o for action in sub._actions for o in action.option_strings if o.startswith("--") and o != "--help"}
        for name, sub in subparsers.choices.items()
    }


def _fenced_blocks(text: str) -> list[list[str]]:
    """The lines of each fenced code block (fences may be indented, inside list items)."""
    blocks: list[list[str]] = []
    inside = False
    for line in text.splitlines():
        if line.strip().startswith("```"):
            inside = not inside
            if inside:
                blocks.append([])
        elif inside:
            blocks[-1].append(line)
    return blocks


def synopses(text: str) -> dict[str, set[str]]:
    """Options by command in the fenced blocks of ``text``: a line ``colmap-autocal CMD`` and its indented lines.

    ``[SEARCH]`` stands for the block's line ``SEARCH (...): ...`` and its indented lines.
    """
    found: dict[str, set[str]] = {}
    search: set[str] = set()
    uses_search: set[str] = set()
    for block in _fenced_blocks(text):
        command = None
        for line in block:
            head = re.match(r"colmap-autocal (?:\[-v\] )?([a-z]+) ", line + " ")
            if head:
                command = head.group(1)
                found.setdefault(command, set())
            elif line.startswith("SEARCH"):
                command = "SEARCH"
            elif not line.startswith(" "):
                command = None
            if command is None:
                continue
            options = set(OPTION.findall(line.split("#")[0]))
            if command == "SEARCH":
                search |= options
            else:
                found[command] |= options
                if "[SEARCH]" in line:
                    uses_search.add(command)
    for command in uses_search:
        found[command] |= search
    return found


@pytest.mark.parametrize("document", ["README.md", "docs/design.md"])
def test_the_documented_synopses_match_the_parsers(document):
    documented = synopses((ROOT / document).read_text())
    options = parser_options()
    for command in ("upgrade", "handeye", "run", "compare", "batch"):
        assert command in documented, f"{document} has no synopsis of {command}"
        missing, unknown = options[command] - documented[command], documented[command] - options[command]
        assert not missing and not unknown, f"{document}, {command}: undocumented {sorted(missing)}, not an option {sorted(unknown)}"
