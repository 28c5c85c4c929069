"""Checks of Markdown pages for tests/test_docs.py and the quickstart's report: relative links resolve
(files, and #anchors to headings that exist, slugged as GitHub does) and `navcmpo ...` command lines parse
with the CLI's own parser, without running them.

- Commands in fenced ```bash / sh / shell / console blocks are parsed in full (the subcommand exists, every
  option is one of its options, values convert, arguments fit), after joining `\\` continuations, dropping
  comments, redirections and `$(...)`, splitting at `&&`, `||`, `;` and `|`, and looking past leading
  VAR=value assignments, `nice -n N`, `time` and `torchrun ... --no-python`. In console blocks only lines
  with a `$ ` prompt are commands. Unlabelled blocks are output or diagrams and are not read.
- Inline code spans that start with `navcmpo ` are synopses (`[--steps T]`, `dingo|go2`): their subcommand
  must exist and every --option they name must be one of its options.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

SHELL_LANGS = {"bash", "sh", "shell", "console", "zsh"}
_FENCE = re.compile(r"^\s*(```|~~~)\s*([\w+-]*)")
_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_INLINE = re.compile(r"(`+)(.+?)\1", re.S)
_SEPARATORS = {"&&", "||", ";", "|", "&", ";;"}
_ASSIGN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*=")


def split_fenced(text: str) -> tuple[str, list[tuple[str, list[str], int]]]:
    """(the text outside fenced blocks, [(language, lines, first line number)] of the blocks)."""
    prose, blocks, block, fence = [], [], None, None
    for number, line in enumerate(text.splitlines(), 1):
        m = _FENCE.match(line)
        if block is None and m:
            fence, block = m.group(1), (m.group(2).lower(), [], number + 1)
            prose.append("")
        elif block is not None and line.strip().startswith(fence) and not line.strip()[len(fence):].strip():
            blocks.append(block)
            block = None
            prose.append("")
        elif block is not None:
            block[1].append(line)
            prose.append("")
        else:
            prose.append(line)
    return "\n".join(prose), blocks


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: link texts kept, lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip()).lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(text: str) -> set[str]:
    """The #anchors of a page's headings (a repeated heading gets -1, -2, ... as on GitHub)."""
    prose, _ = split_fenced(text)
    seen: dict[str, int] = {}
    out = set()
    for line in prose.splitlines():
        m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m:
            base = slug(m.group(1))
            n = seen.get(base, 0)
            seen[base] = n + 1
            out.add(base if n == 0 else f"{base}-{n}")
    return out


def links(text: str) -> list[str]:
    """Link and image targets of the page outside code (fenced blocks and inline spans)."""
    prose, _ = split_fenced(text)
    return _LINK.findall(_INLINE.sub("", prose))


def link_errors(page: Path, text: str | None = None) -> list[str]:
    """One line per relative link of `page` whose file, or heading for a #anchor, does not exist."""
    text = page.read_text() if text is None else text
    errors = []
    for target in links(text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I):  # http:, https:, mailto: ...
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            errors.append(f"{page.name}: {target}: no file {dest}")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest.read_text() if path else text):
            errors.append(f"{page.name}: {target}: no heading #{anchor} in {dest.name}")
    return errors


# ---------------------------------------------------------------- commands

def _without_substitutions(line: str) -> str:
    """`$(...)` (nested too) replaced by one word: its output is a value, not part of the command."""
    out, depth, i = [], 0, 0
    while i < len(line):
        if line.startswith("$(", i):
            if depth == 0:
                out.append("SUBSTITUTED")
            depth, i = depth + 1, i + 2
            continue
        if depth and line[i] == "(":
            depth += 1
        elif depth and line[i] == ")":
            depth -= 1
        elif not depth:
            out.append(line[i])
        i += 1
    return "".join(out)


def shell_lines(lang: str, lines: list[str]) -> list[str]:
    """The command lines of a shell block: console prompts stripped, `\\` continuations joined."""
    if lang == "console":
        lines = [ln.strip()[2:] for ln in lines if ln.strip().startswith("$ ")]
    joined, current = [], ""
    for line in lines:
        if line.rstrip().endswith("\\"):
            current += line.rstrip()[:-1] + " "
        else:
            joined.append(current + line)
            current = ""
    if current:
        joined.append(current)
    return [ln for ln in joined if ln.strip()]


def invocations(line: str) -> list[list[str]]:
    """The argument lists of the navcmpo commands in one shell line (arguments after `navcmpo`)."""
    lex = shlex.shlex(_without_substitutions(line), posix=True, punctuation_chars=";&|<>")
    lex.whitespace_split = True
    tokens, segments = list(lex), [[]]
    for tok in tokens:
        if tok in _SEPARATORS:
            segments.append([])
        else:
            segments[-1].append(tok)
    found = []
    for seg in segments:
        seg = _drop_redirections(seg)
        while seg and _ASSIGN.match(seg[0]):
            seg = seg[1:]
        if seg[:1] == ["time"]:
            seg = seg[1:]
        if seg[:2] == ["nice", "-n"]:
            seg = seg[3:]
        if seg[:1] == ["torchrun"] and "--no-python" in seg:
            seg = seg[seg.index("--no-python") + 1:]
        if seg[:1] == ["navcmpo"]:
            found.append(seg[1:])
        elif seg[:3] == ["python", "-m", "navcmpo_cli.main"]:
            found.append(seg[3:])
    return found


def _drop_redirections(seg: list[str]) -> list[str]:
    out, skip = [], False
    for i, tok in enumerate(seg):
        if skip:
            skip = False
        elif re.fullmatch(r"[<>&]+", tok):
            skip = True  # the operator and its target
            if out and out[-1].isdigit():
                out.pop()  # the 2 of 2>
        else:
            out.append(tok)
    return out


def _click():
    """The click the CLI runs on: typer >= 0.29 carries its own copy."""
    try:
        from typer import _click as click
    except ImportError:
        import click
    return click


def _root():
    import typer.main

    from navcmpo_cli.main import app

    return typer.main.get_command(app)


def _is_group(cmd) -> bool:
    return hasattr(cmd, "resolve_command")


def parse_error(args: list[str]) -> str | None:
    """None when `navcmpo ARGS` parses with the CLI's own click parser (nothing runs), else its message."""
    import typer

    click = _click()
    root = _root()
    try:
        ctx, cmd = root.make_context("navcmpo", list(args)), root
        while _is_group(cmd):
            rest = [*getattr(ctx, "_protected_args", getattr(ctx, "protected_args", [])), *ctx.args]
            if not rest:
                return "no subcommand"
            name, cmd, rest = cmd.resolve_command(ctx, rest)
            ctx = cmd.make_context(name, rest, parent=ctx)
    except typer.Exit as exc:  # --help, --version
        code = getattr(exc, "exit_code", 0)
        return None if code == 0 else f"exit {code}"
    except click.ClickException as exc:
        return exc.format_message() or type(exc).__name__  # NoArgsIsHelpError says nothing
    return None


def _options(cmd) -> set[str]:
    return {o for p in cmd.params for o in (*p.opts, *p.secondary_opts) if o.startswith("-")} | {"--help"}


def synopsis_error(span: str) -> str | None:
    """None when the synopsis `navcmpo SUB ... [--opt X] ...` names an existing subcommand and only its options."""
    cmd, path = _root(), ["navcmpo"]
    for tok in span.split()[1:]:
        if tok in ("...", "…"):
            if _is_group(cmd):
                break  # `navcmpo --debug ...`: any command
            continue
        names = [n for n in re.findall(r"--?[A-Za-z][\w-]*", tok)] if tok.lstrip("[").startswith("-") else []
        if names:
            bad = [n for n in names if n not in _options(cmd)]
            if bad:
                return f"{' '.join(path)} has no option {', '.join(bad)}"
        elif _is_group(cmd):
            sub = cmd.commands.get(tok)
            if sub is None:
                return f"{' '.join(path)} has no subcommand {tok!r}"
            cmd, path = sub, path + [tok]
    return None


def command_errors(text: str) -> list[str]:
    """One line per navcmpo command of a page (fenced shell blocks, inline synopses) that does not parse."""
    prose, blocks = split_fenced(text)
    errors = []
    for lang, lines, first in blocks:
        if lang not in SHELL_LANGS:
            continue
        for line in shell_lines(lang, lines):
            for args in invocations(line):
                err = parse_error(args)
                if err:
                    errors.append(f"block at line {first}: navcmpo {' '.join(args)}: {err}")
    for _, span in _INLINE.findall(prose):
        span = " ".join(span.split())
        if span.startswith("navcmpo "):
            err = synopsis_error(span)
            if err:
                errors.append(f"`{span}`: {err}")
    return errors


def count_commands(text: str) -> int:
    """How many navcmpo invocations the fenced shell blocks hold (to see that the check read them)."""
    _, blocks = split_fenced(text)
    return sum(len(invocations(line)) for lang, lines, _ in blocks if lang in SHELL_LANGS
               for line in shell_lines(lang, lines))
