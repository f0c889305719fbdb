"""The docs stay honest: their command lines parse, their links resolve.

Every ``python train.py ...``, ``python -m stac_brax.<module> ...`` and
``stac-train ...`` line inside a fenced code block of README.md, docs/*.md and
results/README.md is parsed by the real argument parser (train.py's
``build_parser``, ``stac_brax.evaluate.build_parser``, and
``stac_brax.report.main`` with its report writer replaced, since that parser is
built inside ``main``); train.py's flags are also checked by
``config.validate`` and ``envs.canonical_name``, as ``train.py`` checks them
before compiling. Nothing is trained, built or compiled. Every relative Markdown link in those pages must point at a file
of this checkout (and a ``#fragment`` at one of the target page's headings).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib.util
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted([ROOT / "README.md", ROOT / "results" / "README.md", *(ROOT / "docs").glob("*.md")])
SHELL_LANGS = {"", "bash", "sh", "shell", "console", "zsh"}
OPERATORS = {"&&", "||", ";", "|", "&", "(", ")", ";;", "|&"}
PREFIX_COMMANDS = {"nice", "taskset", "env", "time", "nohup", "timeout", "exec"}
ENV_ASSIGNMENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*=")
FENCE = re.compile(r"^(\s*)(```+|~~~+)\s*([\w+-]*)")


# -- extracting commands ---------------------------------------------------------

def code_blocks(text: str):
    """(language, first line number, body) of every fenced code block."""
    blocks, lines, i = [], text.splitlines(), 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        fence, lang, start, body = m.group(2), m.group(3).lower(), i + 1, []
        i += 1
        while i < len(lines) and not lines[i].strip().startswith(fence):
            body.append(lines[i])
            i += 1
        blocks.append((lang, start + 1, "\n".join(body)))
        i += 1
    return blocks


def logical_lines(body: str):
    """(line number offset, text) with backslash-newline continuations joined."""
    out, pending, first = [], "", None
    for n, line in enumerate(body.splitlines()):
        if first is None:
            first = n
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        out.append((first, pending + line))
        pending, first = "", None
    if pending:
        out.append((first, pending))
    return out


def simple_commands(line: str):
    """The simple commands of one shell line: split at ``&&``, ``;``, ``|``, ``&`` and
    subshell parentheses, comments dropped, leading ``VAR=value`` assignments and
    ``nice``/``taskset``/``env``/... prefixes removed. Shell variables (``$SLURM_ARRAY_TASK_ID``)
    stand for a number, as in the examples that use them."""
    line = re.sub(r"\$\{?[A-Za-z_][A-Za-z0-9_]*\}?", "0", line)
    lexer = shlex.shlex(line, posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    lexer.commenters = "#"
    commands, current, redirect = [], [], False
    for token in lexer:
        if redirect:  # the target of a redirection
            redirect = False
        elif token in OPERATORS:
            commands.append(current)
            current = []
        elif re.fullmatch(r"[<>&]+", token):  # >, >>, <, >&, &>: drop it, its target and a fd before it
            redirect = True
            if current and current[-1].isdigit():
                current.pop()
        else:
            current.append(token)
    commands.append(current)
    return [stripped for stripped in (strip_prefixes(c) for c in commands) if stripped]


def strip_prefixes(words: list) -> list:
    words = list(words)
    while words:
        if ENV_ASSIGNMENT.match(words[0]):
            words.pop(0)
        elif words[0] == "cd":  # `cd DIR` alone runs nothing of ours
            return []
        elif words[0] in PREFIX_COMMANDS:
            name = words.pop(0)
            while words and words[0].startswith("-"):  # nice -n 19, nice -5, taskset -c 0, env -i
                option = words.pop(0)
                if option in ("-n", "-c", "-p", "--adjustment", "--cpu-list", "-u", "-s", "-k") and words:
                    words.pop(0)
            if name == "taskset" and words and re.fullmatch(r"(0x)?[0-9a-fA-F,-]+", words[0]):
                words.pop(0)  # the CPU mask or list
            if name == "timeout" and words and re.fullmatch(r"[0-9.]+[smhd]?", words[0]):
                words.pop(0)
        else:
            break
    return words


def project_command(words: list):
    """``(tool, argv)`` for a command of ours (tool: train, report, evaluate, ...), else None."""
    if words and words[0] == "stac-train":
        return "train", words[1:]
    if not words or not re.fullmatch(r"python(3(\.\d+)?)?", words[0]):
        return None
    rest = words[1:]
    while rest and rest[0] in ("-u", "-O", "-B"):
        rest = rest[1:]
    if len(rest) >= 2 and rest[0] == "-m" and rest[1].startswith("stac_brax."):
        return rest[1].removeprefix("stac_brax."), rest[2:]
    if rest and (rest[0] == "train.py" or rest[0].endswith("/train.py")):
        return "train", rest[1:]
    return None


def shell_lines(page: Path):
    """(location, logical line, inline) of every shell line of a page: the lines of its
    fenced shell blocks, and its inline code spans that start with ``python`` or
    ``stac-train`` (those without arguments, such as a bare ``python -m
    stac_brax.evaluate`` in prose, name a tool and are not checked as commands)."""
    text = page.read_text()
    name = page.relative_to(ROOT)
    for lang, start, body in code_blocks(text):
        if lang in SHELL_LANGS:
            for offset, line in logical_lines(body):
                yield f"{name}:{start + offset}", line, False
    for number, line in enumerate(_without_fences(text).splitlines(), 1):
        for span in re.findall(r"`([^`\n]+)`", line):
            words = span.split()
            if len(words) > 1 and re.fullmatch(r"python(3(\.\d+)?)?|stac-train", words[0]):
                yield f"{name}:{number}", span, True


def documented_commands():
    """Every project command line of the pages: ``(location, tool, argv, line)``."""
    found = []
    for page in PAGES:
        for where, line, inline in shell_lines(page):
            for words in simple_commands(line):
                parsed = project_command(words)
                if parsed is not None and not (inline and not parsed[1]):
                    found.append((where, *parsed, shlex.join(words)))
    return found


def documented_scripts():
    """``python some/script.py`` paths (relative) of the pages' shell lines."""
    found = []
    for page in PAGES:
        for where, line, _ in shell_lines(page):
            for words in simple_commands(line):
                if (len(words) >= 2 and re.fullmatch(r"python(3(\.\d+)?)?", words[0])
                        and words[1].endswith(".py") and not words[1].startswith("/")):
                    found.append((where, words[1]))
    return found


def _without_fences(text: str) -> str:
    """The page with its fenced code blocks blanked, line numbers kept."""
    out, fence = [], None
    for line in text.splitlines():
        m = FENCE.match(line)
        if fence is None and m:
            fence = m.group(2)
            out.append("")
        elif fence is not None:
            if line.strip().startswith(fence):
                fence = None
            out.append("")
        else:
            out.append(line)
    return "\n".join(out)


# -- the real parsers -------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def _train_module():
    spec = importlib.util.spec_from_file_location("_train_cli_under_test", ROOT / "train.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # defines the CLI only; main() is not called
    return module


def check_train(argv):
    from stac_brax import config, sweep

    args = vars(_train_module().build_parser().parse_args(argv))
    if args.pop("resume") is not None:
        return  # the run's stored config decides; the flags parsed
    for name in ("overwrite", "no_progress"):
        args.pop(name)
    args["sweep"] = tuple(args["sweep"] or ())
    known = {f.name for f in dataclasses.fields(config.Config)}
    cfg = config.Config(**{k: v for k, v in args.items() if k in known})
    sweep.parse_sweep(cfg.sweep)
    config.validate(cfg.resolved())
    from stac_brax import envs  # the name only: no env is built

    envs.canonical_name(cfg.env)


def check_evaluate(argv):
    from stac_brax import evaluate, video

    args = evaluate.build_parser().parse_args(argv)
    if args.video is not None and args.video.suffix.lower() not in video.VIDEO_SUFFIXES:
        raise AssertionError(f"--video {args.video}: must end in {video.VIDEO_SUFFIXES}")


def check_report(argv, monkeypatch):
    from stac_brax import report

    seen = []
    monkeypatch.setattr(report, "write_report", lambda run_dirs, out, paper, cost=None, unfinished=False: seen.append(run_dirs) or [])
    assert report.main(argv) == 0
    assert seen, "report.main did not get past its argument parser"


# -- tests -----------------------------------------------------------------------------

COMMANDS = documented_commands()


def test_commands_found():
    tools = {tool for _, tool, _, _ in COMMANDS}
    assert {"train", "report", "evaluate"} <= tools, tools
    readme = (ROOT / "README.md").read_text()
    assert "pip install -e . && python train.py --env halfcheetah --num_envs 16 --total_steps 20000" in readme
    assert "pip install -e '.[test]' && pytest" in readme


@pytest.mark.parametrize("where, tool, argv, line", COMMANDS, ids=[c[0] for c in COMMANDS])
def test_documented_command_parses(where, tool, argv, line, monkeypatch, capsys):
    if tool not in ("train", "report", "evaluate"):
        pytest.fail(f"{where}: `{line}` names stac_brax.{tool}, which has no command line here")
    if any(a in ("-h", "--help") for a in argv):
        return  # prints the help; nothing to parse
    try:
        if tool == "train":
            check_train(argv)
        elif tool == "evaluate":
            check_evaluate(argv)
        else:
            check_report(argv, monkeypatch)
    except SystemExit as exit_:
        err = capsys.readouterr().err.strip()
        pytest.fail(f"{where}: `{line}` is refused by its parser (exit {exit_.code}): {err}")
    except Exception as err:  # ConfigError and friends
        pytest.fail(f"{where}: `{line}` is refused: {type(err).__name__}: {err}")


def test_documented_scripts_exist():
    missing = [f"{where}: {path}" for where, path in documented_scripts() if not (ROOT / path).is_file()]
    assert not missing, "scripts named in the docs that do not exist:\n" + "\n".join(missing)


LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def _prose(text: str) -> str:
    """The page without fenced code blocks and inline code spans."""
    return re.sub(r"`[^`\n]*`", "", _without_fences(text))


def _raw_anchors(page: Path) -> set:
    """Anchors of headings including code spans (GitHub keeps their text)."""
    anchors = set()
    for line in _without_fences(page.read_text()).splitlines():
        m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m:
            anchors.add(re.sub(r"[^\w\- ]", "", m.group(1).strip().lower()).replace(" ", "-"))
    return anchors


def test_relative_links_resolve():
    broken = []
    for page in PAGES:
        for target in LINK.findall(_prose(page.read_text())):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I):  # http:, https:, mailto:
                continue
            path, _, fragment = target.partition("#")
            dest = (page.parent / path).resolve() if path else page
            where = f"{page.relative_to(ROOT)}: ({target})"
            if ROOT not in (dest, *dest.parents):
                broken.append(f"{where} points outside the repository")
            elif not dest.exists():
                broken.append(f"{where} does not exist")
            elif fragment and dest.suffix == ".md" and fragment not in _raw_anchors(dest):
                broken.append(f"{where}: no heading #{fragment} in {dest.relative_to(ROOT)}")
    assert not broken, "broken links:\n" + "\n".join(broken)


def test_extraction_handles_shell_syntax():
    body = "\n".join([
        "# a comment line",
        "XLA_FLAGS=--xla_force_host_platform_device_count=2 nice -n 19 taskset -c 0 \\",
        "    python train.py --env hopper \\",
        "    --seeds 4   # trailing comment",
        "pip install -e . && python -m stac_brax.report runs/a --out 'my report' --paper; echo done",
        "(cd host0 && JAX_PROCESS_ID=0 python /path/to/train.py --seeds 2) &",
        "stac-train --env ant 2>&1 | tee log",
    ])
    commands = [project_command(words) for _, line in logical_lines(body) for words in simple_commands(line)]
    commands = [c for c in commands if c is not None]
    assert commands == [
        ("train", ["--env", "hopper", "--seeds", "4"]),
        ("report", ["runs/a", "--out", "my report", "--paper"]),
        ("train", ["--seeds", "2"]),
        ("train", ["--env", "ant"]),
    ]
    assert isinstance(_train_module().build_parser(), argparse.ArgumentParser)
