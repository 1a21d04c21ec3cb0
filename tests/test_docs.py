"""The commands shown in README.md and docs/ must match the real command line, so the docs cannot drift."""

import re
import shlex
from pathlib import Path

import pytest

from cvd.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "examples" / "README.md"]
COMMAND = re.compile(r"(?<![\w/.-])cvd ([a-z][a-z-]*)((?:[^`\n#|])*)")


def _subparsers():
    parser = build_parser()
    action = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return parser, action.choices


def doc_commands() -> list[tuple[str, str, str, bool]]:
    """(file, sub-command, rest of the line, in a code block) for every ``cvd SUB ...`` in the docs."""
    found = []
    for path in DOCS:
        if path.is_file():
            block = False
            for line in path.read_text().splitlines():
                if line.lstrip().startswith("```"):
                    block = not block
                    continue
                for m in COMMAND.finditer(line):
                    if block and "#" in line[:m.start()]:
                        continue  # a shell comment that mentions a command
                    found.append((path.name, m.group(1), m.group(2).strip(), block or line.startswith("    ")))
    return found


def test_the_docs_show_commands():
    subs = {sub for _, sub, _, _ in doc_commands()}
    assert {"process", "batch", "export", "bench", "train-prior", "predict", "export-model"} <= subs


@pytest.mark.parametrize("where, sub, rest, block", doc_commands())
def test_doc_command_matches_the_cli(where, sub, rest, block):
    parser, subs = _subparsers()
    assert sub in subs, f"{where}: cvd {sub} is not a command"
    options = subs[sub]._option_string_actions
    for flag in re.findall(r"(?<![\w-])(--?[a-zA-Z][\w-]*)", rest):
        assert flag in options, f"{where}: cvd {sub} has no option {flag}"
    concrete = block and not re.search(r"[\[\]<>]|\.\.\.|\b[A-Z][A-Z_]*\b", rest)
    if concrete:  # a command in a code block without placeholders or optional parts: the whole line must parse
        parser.parse_args([sub, *shlex.split(rest)])
