"""The README stays true to the code: its commands parse, its Make targets and paths exist, and
its Layout names the repo's folders.

What is checked:

- Commands: every line starting with ``study `` in any code block of the README (indented or
  fenced; the "## Commands" section must have some) parses with ``study.cli.build_parser()``.
  A trailing ``# comment`` is dropped; ``a b | c`` lists alternatives, each replacing as many
  trailing words of the first as it has (``study bench physics | train`` is ``study bench
  physics`` and ``study bench train``); ``[...]`` parts are optional (tested with and
  without); ``WORD...`` stands for one ``WORD`` and a lone ``...`` for nothing. Inline
  ``study ...`` spans may be partial mentions, so for them only the subcommand words and the
  ``--options`` are checked against the parser; a lone inline ``--option`` must be an option
  of some command.
- Make: every ``make X`` (code blocks and inline spans, ``&&`` chains included) and every
  bare name in backticks in a paragraph that starts with "Make targets:" is a rule of the
  Makefile; the ``$(STUDY) ...`` lines of a named target's recipe parse too (Makefile
  variables substituted, ``VAR=value`` words of the README line first).
- A ``study sweep run|show FILE --scale S [--only K=V]`` command (code block or recipe) also
  expands: FILE loads, defines scale S and the filters select at least one cell.
- Paths: a backticked word that looks like a repo path (starts with study/, sweeps/,
  results/, scripts/, docs/, tests/, robots/, analysis/, or is a top-level file such as
  Makefile, pyproject.toml, README.md) must exist, i.e. be a file or folder tracked by git
  (on disk when the tree is not a git checkout). Words of code-block lines are checked the
  same way, except results/ ones (a command's outputs). The folders of source (everything but
  results/) must always exist. A results/ path is *marked as generated*, and may be absent,
  when

  1. it holds a placeholder: ``<...>``, ``{...}``, ``*`` or ``...``; or
  2. git ignores it (.gitignore: an output the repo never ships); or
  3. a sentence that names it (in any of its mentions, trailing ``/`` ignored) says it is
     produced: "written", "writes", "writing", "generated", "appears after", "unpacked
     into" or "exported to".

  Text between ``<!-- results...:begin -->`` and ``<!-- results...:end -->`` is written by
  ``make figures`` (study.report.claims, tested there) and is not checked here.
- Layout: the first-column entries of the "## Layout" block are exactly the top-level
  folders tracked by git (dot-folders aside), and the modules its study/ entry names exist.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import re
import shlex
import subprocess
from functools import lru_cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
MAKEFILE = ROOT / "Makefile"
PATH_PREFIXES = ("study/", "sweeps/", "results/", "scripts/", "docs/", "tests/", "robots/", "analysis/")
TOP_FILES = ("Makefile", "pyproject.toml", "README.md", "LICENSE", ".gitignore")
GENERATED_WORDS = ("written", "writes", "writing", "generated", "appears after", "unpacked into", "exported to")
PLACEHOLDER = re.compile(r"<[^>]*>|\{[^}]*\}|\*|\.\.\.")
MARKERS = re.compile(r"<!--\s*results[\w:-]*:begin\s*-->.*?<!--\s*results[\w:-]*:end\s*-->", re.S)


# ----------------------------------------------------------------------------- reading the README


def _text() -> str:
    return README.read_text()


def _hand_written(text: str) -> str:
    """The README without its generated blocks."""
    return MARKERS.sub("", text)


def sections(text: str) -> dict[str, str]:
    """``## Heading`` -> its body (up to the next ``## `` heading)."""
    out, name, buf = {}, "", []
    for line in text.splitlines():
        m = re.match(r"##\s+(.*?)\s*$", line)
        if m and not line.startswith("###"):
            out[name] = "\n".join(buf)
            name, buf = m.group(1), []
        else:
            buf.append(line)
    out[name] = "\n".join(buf)
    return out


def code_blocks(text: str) -> list[list[str]]:
    """The code blocks of a markdown text (indented by 4 spaces after a blank line, or fenced),
    as lists of lines without the indent; ``\\`` continuation lines are joined."""
    blocks, lines, i = [], text.splitlines(), 0
    prev_blank = True
    while i < len(lines):
        line = lines[i]
        if re.match(r"\s*(```|~~~)", line):
            fence = line.strip()[:3]
            j, body = i + 1, []
            while j < len(lines) and not lines[j].strip().startswith(fence):
                body.append(lines[j])
                j += 1
            blocks.append(body)
            i, prev_blank = j + 1, False
            continue
        if prev_blank and line.startswith("    ") and line.strip():
            body = []
            while i < len(lines) and (lines[i].startswith("    ") or not lines[i].strip()):
                body.append(lines[i][4:])
                i += 1
            while body and not body[-1].strip():
                body.pop()
            blocks.append(body)
            prev_blank = True
            continue
        prev_blank = not line.strip()
        i += 1
    out = []
    for body in blocks:
        joined, cur = [], ""
        for line in body:
            if line.rstrip().endswith("\\"):
                cur += line.rstrip()[:-1] + " "
                continue
            joined.append(cur + line)
            cur = ""
        if cur:
            joined.append(cur)
        out.append(joined)
    return out


def inline_spans(text: str) -> list[str]:
    """Backticked spans outside code blocks, whitespace (line breaks too) collapsed."""
    return [" ".join(s.split()) for s in re.findall(r"`([^`]+)`", _prose(text))]


def _prose(text: str) -> str:
    """The text without its code blocks (so their lines are not read as prose)."""
    keep, lines, prev_blank, in_fence = [], text.splitlines(), True, False
    indented = False
    for line in lines:
        if re.match(r"\s*(```|~~~)", line):
            in_fence = not in_fence
            keep.append("")
            continue
        if in_fence:
            keep.append("")
            continue
        if indented and (line.startswith("    ") or not line.strip()):
            keep.append("")
            continue
        indented = False
        if prev_blank and line.startswith("    ") and line.strip():
            indented = True
            keep.append("")
            continue
        prev_blank = not line.strip()
        keep.append(line)
    return "\n".join(keep)


def _strip_comment(line: str) -> str:
    return re.sub(r"(^|\s)#.*$", "", line).strip()


def _code_lines(text: str | None = None) -> list[str]:
    """Every code-block line of the hand-written README (or ``text``), comments dropped."""
    text = _text() if text is None else text
    return [c for b in code_blocks(_hand_written(text)) for c in map(_strip_comment, b) if c]


# ----------------------------------------------------------------------------- the CLI


@lru_cache(maxsize=1)
def _parser() -> argparse.ArgumentParser:
    from study import cli

    return cli.build_parser()


def _subparsers(p: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            return a.choices
    return {}


def _all_parsers(p: argparse.ArgumentParser | None = None) -> list[argparse.ArgumentParser]:
    p = p or _parser()
    out = [p]
    for sp in _subparsers(p).values():
        out += _all_parsers(sp)
    return out


def expand(command: str) -> list[list[str]]:
    """The argument lists a README command line stands for (without the leading ``study``);
    see the module docstring for the notation."""
    command = _strip_comment(command)
    alts = [a.strip() for a in re.split(r"\s+\|\s+", command)]
    first = alts[0].split()
    variants_text = [alts[0]]
    for alt in alts[1:]:
        words = alt.split()
        if len(words) >= len(first):
            variants_text.append(alt)
        else:
            variants_text.append(" ".join(first[: len(first) - len(words)] + words))
    out = []
    for v in variants_text:
        options = [v]
        if re.search(r"\[[^\[\]]*\]", v):
            options = [re.sub(r"\s*\[[^\[\]]*\]", "", v), re.sub(r"\[([^\[\]]*)\]", r"\1", v)]
        for o in options:
            words = []
            for w in shlex.split(o):
                if w == "...":
                    continue
                words.append(w[:-3] if w.endswith("...") else w)
            if words[:1] != ["study"]:
                raise ValueError(f"not a study command: {command!r}")
            if words[1:] not in out:
                out.append(words[1:])
    return out


def _parse(argv: list[str], where: str) -> None:
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            args = _parser().parse_args(argv)
    except SystemExit as e:
        pytest.fail(f"{where}: `study {shlex.join(argv)}` does not parse (exit {e.code}): {err.getvalue().strip()}")
    if not getattr(args, "func", None):
        pytest.fail(f"{where}: `study {shlex.join(argv)}` names no command (no func)")
    if getattr(args, "command", None) == "sweep" and getattr(args, "file", None) and getattr(args, "scale", None):
        # a sweep command also names a sweep file, a scale it defines and --only filters that select
        # cells: expanding the plan reads TOML only (nothing is trained or written)
        from study import sweep

        try:
            plan = sweep.expand(sweep.load(ROOT / args.file), args.scale, only=args.only or ())
        except (sweep.SweepError, OSError, ValueError) as e:
            pytest.fail(f"{where}: `study {shlex.join(argv)}`: {e}")
        if not plan.cells:
            pytest.fail(f"{where}: `study {shlex.join(argv)}` selects no cell")


def _check_mention(words: list[str]) -> list[str]:
    """Problems of a partial ``study ...`` mention: unknown subcommand words or options."""
    p, path, problems = _parser(), ["study"], []
    rest = list(words)
    while rest and not rest[0].startswith("-"):
        subs = _subparsers(p)
        if not subs:
            break
        w = rest.pop(0)
        if w not in subs:
            problems.append(f"`{' '.join(path)}` has no subcommand {w!r} (valid: {', '.join(subs)})")
            return problems
        p = subs[w]
        path.append(w)
    for w in rest:
        if w.startswith("--") and w.split("=", 1)[0] not in p._option_string_actions:
            problems.append(f"`{' '.join(path)}` has no option {w.split('=', 1)[0]}")
    return problems


# ----------------------------------------------------------------------------- Makefile


@lru_cache(maxsize=1)
def makefile() -> tuple[dict[str, str], dict[str, list[str]]]:
    """(variables, target -> recipe lines) of the Makefile."""
    vars_, rules, cur = {}, {}, None
    for line in MAKEFILE.read_text().splitlines():
        if line.startswith("\t"):
            if cur is not None:
                rules[cur].append(line.strip())
            continue
        m = re.match(r"(?:export\s+)?([A-Za-z_][A-Za-z0-9_]*)\s*(\?=|:=|::=|=)\s*(.*?)\s*$", line)
        if m:
            vars_.setdefault(m.group(1), re.sub(r"\s+#.*$", "", m.group(3)))
            cur = None
            continue
        m = re.match(r"([A-Za-z0-9_][A-Za-z0-9_.-]*)\s*:(?!=)", line)
        if m:
            cur = m.group(1)
            rules.setdefault(cur, [])
            continue
        if line.strip() and not line.startswith(" "):
            cur = None
    return vars_, rules


def _subst(s: str, vars_: dict[str, str], depth: int = 0) -> str:
    if depth > 10:
        return s
    out = re.sub(r"\$\(([A-Za-z_][A-Za-z0-9_]*)\)", lambda m: vars_.get(m.group(1), ""), s)
    return out if out == s else _subst(out, vars_, depth + 1)


def make_invocations(text: str) -> list[tuple[str, list[str], dict[str, str]]]:
    """(README text, targets, VAR=value overrides) of every ``make ...`` it shows."""
    found = []
    chunks = _code_lines(text) + inline_spans(_hand_written(text))
    for chunk in chunks:
        for part in re.split(r"\s*(?:&&|;|\|\|)\s*", chunk):
            words = part.split()
            if not words or words[0] != "make":
                continue
            targets = [w for w in words[1:] if "=" not in w and not w.startswith("-")]
            overrides = dict(w.split("=", 1) for w in words[1:] if "=" in w and not w.startswith("-"))
            found.append((part, targets, overrides))
    return found


def make_target_list(text: str) -> list[str]:
    """Bare names in backticks in the paragraph(s) starting with "Make targets:"."""
    out = []
    for para in re.split(r"\n\s*\n", _prose(_hand_written(text))):
        if para.strip().lower().startswith("make targets:"):
            out += [s for s in re.findall(r"`([^`]+)`", para) if re.fullmatch(r"[a-z][a-z0-9_-]*", s)]
    return out


# ----------------------------------------------------------------------------- paths


@lru_cache(maxsize=1)
def tracked() -> frozenset[str] | None:
    """Files tracked by git (None when this is not a git checkout)."""
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    return frozenset(p for p in out.decode().split("\0") if p)


@lru_cache(maxsize=1)
def tracked_dirs() -> frozenset[str]:
    files = tracked() or frozenset()
    return frozenset(str(Path(f).parents[i]) for f in files for i in range(len(Path(f).parents) - 1))


def exists(path: str) -> bool:
    p = path.rstrip("/")
    if tracked() is None:
        return (ROOT / p).exists()
    return p in tracked() or p in tracked_dirs()


def ignored(path: str) -> bool:
    if tracked() is None:
        return False
    r = subprocess.run(["git", "check-ignore", "-q", "--no-index", path], cwd=ROOT, capture_output=True)
    return r.returncode == 0


def looks_like_path(word: str) -> bool:
    word = word.strip("\"'(),")
    return word.startswith(PATH_PREFIXES) or word in TOP_FILES


def _sentences(text: str) -> list[str]:
    """Sentences of the prose; backticked spans kept whole, line breaks collapsed."""
    spans = []

    def hide(m):
        spans.append(m.group(0))
        return f"\0{len(spans) - 1}\0"

    hidden = re.sub(r"`[^`]+`", hide, _prose(text))
    out = []
    for para in re.split(r"\n\s*\n", hidden):
        for s in re.split(r"(?<=[.;!?])\s+|\n(?=#)", para):
            out.append(" ".join(re.sub(r"\0(\d+)\0", lambda m: spans[int(m.group(1))], s).split()))
    return out


def path_mentions(text: str) -> list[tuple[str, str]]:
    """(path, sentence) for each repo-looking path in backticks in the prose."""
    out = []
    for s in _sentences(_hand_written(text)):
        for span in re.findall(r"`([^`]+)`", s):
            words = span.split()
            if words and looks_like_path(words[0]):
                out.append((words[0].strip("\"'(),"), s))
            elif words and words[0] in ("study", "make", "python"):
                out += [(w, s) for w in words[1:] if looks_like_path(w) and not w.startswith("results/")]
    return out


def _marked(sentence: str) -> bool:
    low = sentence.lower()
    return any(re.search(rf"\b{w}\b", low) for w in GENERATED_WORDS)


def path_problems(text: str) -> list[str]:
    mentions = path_mentions(text)
    marked = {p.rstrip("/") for p, s in mentions if _marked(s)}
    problems = []
    seen = set()
    for p, s in mentions:
        if (p, s) in seen:
            continue
        seen.add((p, s))
        if exists(p):
            continue
        if p.startswith("results/"):
            if PLACEHOLDER.search(p) or ignored(p) or p.rstrip("/") in marked:
                continue
            problems.append(f"`{p}` does not exist and is not marked as generated, in: {s!r}")
        else:
            problems.append(f"`{p}` does not exist, in: {s!r}")
    for line in _code_lines(text):
        for w in line.split():
            w = w.strip("\"'(),")
            if looks_like_path(w) and not w.startswith("results/") and not PLACEHOLDER.search(w) and not exists(w):
                problems.append(f"`{w}` (code block) does not exist, in: {line!r}")
    return problems


# ----------------------------------------------------------------------------- tests


def test_commands_section_parses():
    secs = sections(_text())
    assert "Commands" in secs, "README has no '## Commands' section"
    lines = [l for b in code_blocks(secs["Commands"]) for l in b if re.match(r"study\s", l.strip())]
    assert len(lines) >= 5, f"the Commands section shows only {len(lines)} study command(s)"
    for line in lines:
        for argv in expand(line):
            _parse(argv, f"README Commands: {line.strip()!r}")


def test_every_study_line_in_code_blocks_parses():
    lines = [l for l in _code_lines() if re.match(r"study\s", l)]
    assert lines
    for line in lines:
        for argv in expand(line):
            _parse(argv, f"README code block: {line!r}")


def test_inline_study_mentions_name_real_commands_and_options():
    problems = []
    options = {o for p in _all_parsers() for o in p._option_string_actions}
    for span in inline_spans(_hand_written(_text())):
        words = span.split()
        if words[:1] == ["study"]:
            problems += [f"`{span}`: {p}" for p in _check_mention(words[1:])]
        elif words and words[0].startswith("--") and words[0].split("=", 1)[0] not in options:
            problems.append(f"`{span}`: no study command has the option {words[0].split('=', 1)[0]}")
    assert not problems, "\n".join(problems)


def test_make_targets_exist():
    text = _text()
    vars_, rules = makefile()
    problems = []
    invocations = make_invocations(text)
    assert invocations, "README shows no `make ...` line"
    named = [(t, f"`{part}`") for part, ts, _ in invocations for t in ts]
    listed = make_target_list(text)
    named += [(t, "the 'Make targets:' list") for t in listed]
    for t, where in named:
        if t not in rules:
            problems.append(f"{where}: Makefile has no target {t!r} (targets: {', '.join(sorted(rules))})")
    assert not problems, "\n".join(problems)


def test_make_recipes_of_readme_targets_parse():
    """The study commands a named target runs parse, with the README line's VAR=value words."""
    vars_, rules = makefile()
    checked = 0
    for part, targets, overrides in make_invocations(_text()) + [(t, [t], {}) for t in make_target_list(_text())]:
        for t in targets:
            for recipe in rules.get(t, []):
                if "$(STUDY)" not in recipe:
                    continue
                cmd = re.split(r"\s*(?:&&|;|\|\|)\s*", recipe.split("$(STUDY)", 1)[1])[0]
                argv = shlex.split(_subst(cmd, {**vars_, **overrides}))
                _parse(argv, f"`{part}` -> Makefile recipe {recipe!r}")
                for w in argv:
                    if looks_like_path(w) and not w.startswith("results/") and not exists(w):
                        pytest.fail(f"`{part}` -> Makefile recipe {recipe!r}: {w} does not exist")
                checked += 1
    assert checked


def test_paths_exist_or_are_marked_generated():
    problems = path_problems(_text())
    assert not problems, "\n".join(problems)


def test_layout_lists_the_top_level_folders():
    secs = sections(_text())
    assert "Layout" in secs, "README has no '## Layout' section"
    entries, study_text = [], ""
    for block in code_blocks(secs["Layout"]):
        current = None
        for line in block:
            m = re.match(r"(\S+)/(\s|$)", line)
            if m:
                current = m.group(1)
                entries.append(current)
            if current == "study":
                study_text += " " + line
    files = tracked()
    if files is None:
        real = {p.name for p in ROOT.iterdir() if p.is_dir() and not p.name.startswith(".")}
        real -= {"build", "__pycache__"} | {p.name for p in ROOT.glob("*.egg-info")}
    else:
        real = {f.split("/", 1)[0] for f in files if "/" in f and not f.startswith(".")}
    listed = set(entries)
    assert len(entries) == len(listed), f"Layout lists a folder twice: {entries}"
    missing, extra = sorted(real - listed), sorted(listed - real)
    assert not missing and not extra, (f"README Layout: folders tracked by git but not listed: {missing}; "
                                       f"listed but not in the repo: {extra}")
    m = re.search(r"bottom to top:\s*([^(]*)\(", study_text)
    assert m, "README Layout: the study/ entry lists its stages after 'bottom to top:'"
    names = [n.strip() for n in m.group(1).split(",") if n.strip()]
    absent = [n for n in names if not ((ROOT / "study" / n).is_dir() if n.endswith("/")
                                       else (ROOT / "study" / f"{n}.py").is_file())]
    assert names and not absent, f"README Layout names stages that study/ does not have: {absent}"
    on_disk = {p.name + "/" for p in (ROOT / "study").iterdir() if (p / "__init__.py").is_file()}
    assert on_disk <= set(names), f"README Layout leaves out the study/ folders {sorted(on_disk - set(names))}"


# ----------------------------------------------------------------------------- the test's own rules


def test_expand_notation():
    assert expand("study bench physics | train   # throughput") == [["bench", "physics"], ["bench", "train"]]
    assert expand("study figures [--readme README.md] # x") == [["figures"], ["figures", "--readme", "README.md"]]
    assert expand("study motions check PATH...") == [["motions", "check", "PATH"]]
    assert expand("study eval CKPT ...") == [["eval", "CKPT"]]


def test_rules_catch_typos():
    """A typo'd path, target or command fails; placeholders and marked outputs pass."""
    text = ("Intro.\n\n## Commands\n\n    study robots\n    study robotz\n\nRuns `sweeps/smok.toml`, "
            "writing `results/nope/`. See `results/absent/` and `results/<sweep>/`.\n")
    probs = path_problems(text)
    flagged = {p.split("`")[1] for p in probs}
    assert flagged == {"sweeps/smok.toml", "results/absent/"}, probs
    err = io.StringIO()
    with pytest.raises(SystemExit), contextlib.redirect_stderr(err):
        _parser().parse_args(expand("study robotz")[0])
    assert _check_mention(["sweep", "runn"]) and _check_mention(["pretrain", "--robots"])
    assert not _check_mention(["sweep", "run"])
    assert "sweep-scope" in makefile()[1] and "sweep-scop" not in makefile()[1]
