"""Every command in the README and docs/ parses as written: each ``trnet ...`` line against the
CLI's parser, and each ``python examples/....py`` / ``python -m ...`` line against that script's
own argparse (the script runs up to its ``parse_args`` and stops there). Usage synopses with
``[...]``, ``|`` or ``...`` are skipped; placeholders such as ``DIR`` parse like any path."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PREFIXES = ("trnet ", "python examples/", "python -m trnet", "torchrun ")


def _lines(text: str) -> list[str]:
    """Commands from fenced blocks (with ``\\`` continuations joined) and inline code."""
    out: list[str] = []
    for block in re.findall(r"```(?:bash|sh|console)?\n(.*?)```", text, flags=re.S):
        joined = re.sub(r"\\\n\s*", " ", block)
        out += [ln.strip() for ln in joined.splitlines()]
    # inline code counts when it is a whole command (two options or more), not a mention of one
    # command's option in prose
    out += [c for c in re.findall(r"(?<!`)`([^`\n]+)`(?!`)", text) if c.count(" --") >= 2]
    return out


# placeholders that stand for numbers in the docs; paths (DIR, RUN, ...) parse as they are
NUMBERS = {"N": "2", "K": "2", "F": "0.1"}


def _words(line: str) -> list[str]:
    return [NUMBERS.get(w, w) for w in shlex.split(line)]


def _commands() -> list[tuple[str, str]]:
    found = {}
    for doc in DOCS:
        for line in _lines(doc.read_text()):
            line = line.split("  #")[0].split(" # ")[0].strip().lstrip("$ ").strip()
            if not line.startswith(PREFIXES) or re.search(r"\[|\||\.\.\.|\$|<|>|;|&&", line):
                continue
            try:
                shlex.split(line)
            except ValueError:
                continue
            found.setdefault(line, f"{doc.relative_to(ROOT)}")
    return sorted((doc, line) for line, doc in found.items())


COMMANDS = _commands()
DRIVER = r"""
import argparse, json, runpy, sys, warnings
warnings.simplefilter("ignore")
class Parsed(Exception):
    pass
orig = argparse.ArgumentParser.parse_args
def parse_args(self, args=None, namespace=None):
    orig(self, args, namespace)
    raise Parsed
argparse.ArgumentParser.parse_args = parse_args
results = {}
import os
for line, argv in json.loads(sys.argv[1]):
    sys.argv = argv[1:] if argv[0] != "-m" else [argv[1], *argv[2:]]
    for name, mod in list(sys.modules.items()):  # an example's sibling modules (run, ...)
        where = os.path.abspath(getattr(mod, "__file__", None) or "/")
        if where.startswith(os.path.abspath("examples")):
            del sys.modules[name]
    if argv[0] != "-m":
        sys.path.insert(0, os.path.dirname(os.path.abspath(argv[1])))
    try:
        if argv[0] == "-m":
            runpy.run_module(argv[1], run_name="__main__", alter_sys=True)
        else:
            runpy.run_path(argv[1], run_name="__main__")
        results[line] = "ran past parse_args without parsing"
    except Parsed:
        results[line] = "ok"
    except SystemExit as e:
        results[line] = f"exit {e.code}"
    except BaseException as e:
        results[line] = f"{type(e).__name__}: {e}"
    if argv[0] != "-m":
        sys.path.pop(0)
print(json.dumps(results))
"""


def test_the_docs_name_commands():
    kinds = {line.split()[0] for _, line in COMMANDS}
    assert {"trnet", "python"} <= kinds and len(COMMANDS) >= 30


@pytest.mark.parametrize("doc,line", [c for c in COMMANDS if c[1].startswith("trnet ")],
                         ids=lambda x: x[:60])
def test_trnet_command_parses(doc, line, capsys):
    from trnet.cli import build_parser

    words = _words(line)
    try:
        build_parser().parse_args(words[1:])
    except SystemExit as e:
        pytest.fail(f"{doc}: `{line}` does not parse (exit {e.code}): "
                    f"{capsys.readouterr().err.strip()}")


def test_script_commands_parse():
    """All ``python ...`` and ``torchrun ...`` lines in one interpreter (imports are paid once)."""
    todo = []
    for _, line in COMMANDS:
        words = _words(line)
        if words[0] == "torchrun":
            words = words[words.index("-m"):] if "-m" in words else []
            if words[1:2] == ["trnet"]:
                continue  # `torchrun -m trnet train ...`: the trnet lines are parsed above
        elif words[0] == "python":
            words = words[1:]
        if not words or words[:2] == ["-m", "pytest"]:
            continue
        todo.append((line, words if words[0] == "-m" else ["run", *words]))
    assert todo
    r = subprocess.run([sys.executable, "-c", DRIVER, json.dumps(todo)], cwd=ROOT,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    results = json.loads(r.stdout.strip().splitlines()[-1])
    bad = {line: why for line, why in results.items() if why != "ok"}
    assert not bad, "\n".join(f"`{line}`: {why}" for line, why in bad.items())
