"""The documentation tells the truth about the software: every `momentba ...` command and option in
README.md and docs/*.md parses, every `python SCRIPT.py` named exists with the options shown, every
`make TARGET` is in the Makefile, every relative link and `file.py:name` reference resolves, the
README's Python example runs, the headline table is the generated one, and the API reference builds.
"""
from __future__ import annotations

import argparse
import glob
import importlib.util
import re
import shlex
from pathlib import Path

import numpy as np
import pytest

from conftest import load_script

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))
#: folders of the repository whose files the docs may name
REPO_DIRS = ("momentba_plugin/", "eval/", "benchmarks/", "adapters/", "tests/", "docs/")
#: the hooks' rule: the docs describe the software, not how or when the work was done
WORK_NOTES = re.compile(r"this round|previous round|[0-9]{2}:[0-9]{2} UTC|other jobs", re.I)

FENCE = re.compile(r"^```[^\n]*\n(.*?)^```", re.M | re.S)
SPAN = re.compile(r"`([^`\n]+)`")


# ------------------------------------------------------------------------------------------- parsing
def doc_text(path: Path) -> str:
    return path.read_text(encoding="utf-8")


def code_lines(text: str) -> list[str]:
    """Command-like lines: each line of a fenced block (continuations joined), each inline span,
    each line indented by four spaces."""
    lines: list[str] = []
    for block in FENCE.findall(text):
        for line in block.splitlines():
            stripped = line.strip()
            if lines and (stripped.startswith("[") or stripped.startswith("--")) and line[:1].isspace():
                lines[-1] += " " + stripped  # a usage line continued on the next one
            elif lines and lines[-1].endswith("\\"):
                lines[-1] = lines[-1][:-1] + " " + stripped
            else:
                lines.append(stripped)
    prose = FENCE.sub("", text)
    lines += SPAN.findall(prose)
    lines += [m.strip() for m in re.findall(r"^    (\S.*)$", prose, re.M)]
    return lines


def tokens(command: str) -> list[str]:
    """Words of one command, without comments, brackets of optional parts and alternatives."""
    command = re.sub(r"\s#.*$", "", command)
    command = re.sub(r"[\[\]{}()]", " ", command)
    try:
        words = shlex.split(command)
    except ValueError:
        words = command.split()
    out = []
    for w in words:
        out += [p for p in w.split("|") if p] if w.startswith("-") or "|" in w else [w]
    return [w.strip(",;.`") for w in out if w.strip(",;.`")]


def commands(prefix_re: str) -> list[tuple[str, str]]:
    """(doc file, command text from the match on) for every code line containing ``prefix_re``."""
    found = []
    for doc in DOCS:
        for line in code_lines(doc_text(doc)):
            for m in re.finditer(prefix_re, line):
                found.append((doc.name, line[m.start():]))
    return found


def momentba_commands():
    return commands(r"(?<![\w./-])momentba\s+(?=[a-z-])")


def script_commands():
    return commands(r"(?<![\w-])python3?\s+(?:-m\s+)?[\w./-]+")


def make_commands():
    return commands(r"(?<![\w-])make\s+(?=[a-z])")


# ------------------------------------------------------------------------------------------- the CLI
def _subparsers(parser: argparse.ArgumentParser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action
    return None


def _options(parser: argparse.ArgumentParser) -> set[str]:
    return {opt for action in parser._actions for opt in action.option_strings}


def check_momentba(words: list[str], root: argparse.ArgumentParser) -> list[str]:
    """Problems of one `momentba ...` command: an unknown subcommand or an option its parser lacks."""
    problems = []
    parser, path, allowed = root, ["momentba"], _options(root)
    rest = words[1:]
    while rest:
        sub = _subparsers(parser)
        word = rest[0]
        if sub is None or word.startswith("-"):
            break
        if word not in sub.choices:
            if word in ("...", "…") or not re.fullmatch(r"[a-z][a-z-]*", word):
                return problems  # a placeholder such as `momentba train ...`
            return [f"{' '.join(path)}: no subcommand {word!r} (has {sorted(sub.choices)})"]
        parser = sub.choices[word]
        path.append(word)
        allowed |= _options(parser)
        rest = rest[1:]
    for word in rest:
        if word.startswith("--"):
            opt = word.split("=", 1)[0]
            if opt not in allowed:
                problems.append(f"{' '.join(path)}: no option {opt}")
    return problems


@pytest.fixture(scope="module")
def cli_parser():
    from momentba_plugin.cli import build_parser

    return build_parser()


def test_docs_name_commands():
    """The checks below look at something: the README shows the main commands."""
    names = {" ".join(tokens(c)[:2]) for _, c in momentba_commands()}
    assert {"momentba run", "momentba eval", "momentba rpe", "momentba demo"} <= names
    assert any("make demo" in c for _, c in make_commands()) and any("make test" in c for _, c in make_commands())


def test_every_documented_momentba_command_parses(cli_parser):
    problems = []
    for doc, command in momentba_commands():
        problems += [f"{doc}: `{command}`: {p}" for p in check_momentba(tokens(command), cli_parser)]
    assert not problems, "\n".join(problems)


def test_the_checker_catches_a_wrong_command(cli_parser):
    assert check_momentba(tokens("momentba run SEQ --out D --no-such-option"), cli_parser)
    assert check_momentba(tokens("momentba frobnicate --out D"), cli_parser)
    assert not check_momentba(tokens("momentba run SEQ --out D [--frontend learned|ncc]"), cli_parser)


# ----------------------------------------------------------------------------------- scripts, make
def _script_file(words: list[str]):
    """(path of the script or module file, its option words) of a `python ...` command, or None
    where it runs something that is not ours (pytest, pip)."""
    if len(words) < 2 or words[1] == "-c" or (words[1].startswith("-") and words[1] != "-m"):
        return None  # an inline program, or the interpreter's own flags (python -O)
    if words[1] == "-m":
        module = words[2]
        if module.split(".")[0] not in ("momentba_plugin", "adapters", "eval", "benchmarks"):
            return None
        spec = importlib.util.find_spec(module)
        return (Path(spec.origin) if spec and spec.origin else ROOT / (module.replace(".", "/") + ".py")), words[3:]
    return ROOT / words[1], words[2:]


def test_every_documented_script_exists_with_its_options():
    problems = []
    for doc, command in script_commands():
        words = tokens(command)
        found = _script_file(words)
        if found is None:
            continue
        path, args = found
        if not path.is_file():
            problems.append(f"{doc}: `{command}`: {path.relative_to(ROOT)} does not exist")
            continue
        source = path.read_text()
        for word in args:
            opt = word.split("=", 1)[0]
            if opt.startswith("--") and f'"{opt}"' not in source and f"'{opt}'" not in source:
                problems.append(f"{doc}: `{command}`: {path.relative_to(ROOT)} defines no option {opt}")
    assert not problems, "\n".join(problems)


def makefile_targets() -> set[str]:
    text = (ROOT / "Makefile").read_text()
    targets = set()
    for m in re.finditer(r"^([A-Za-z][\w.-]*(?:[ \t]+[A-Za-z][\w.-]*)*)[ \t]*:(?!=)", text, re.M):
        targets |= set(m.group(1).split())
    return targets


def test_every_documented_make_target_exists():
    targets = makefile_targets()
    assert {"demo", "test"} <= targets
    missing = [f"{doc}: `{c}`" for doc, c in make_commands() if tokens(c)[1] not in targets]
    assert not missing, "no such Makefile target:\n" + "\n".join(missing)


# -------------------------------------------------------------------------- links, paths, references
def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*_]|\[([^\]]*)\]\([^)]*\)", lambda m: m.group(1) or "", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    text = FENCE.sub("", doc_text(path))
    return {slug(h) for h in re.findall(r"^#+\s+(.*)$", text, re.M)}


def test_every_relative_link_resolves():
    problems = []
    for doc in DOCS:
        text = FENCE.sub("", doc_text(doc))
        for target in re.findall(r"\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)", text):
            if re.match(r"[a-z]+:", target):
                continue  # http(s), mailto
            file_part, _, anchor = target.partition("#")
            dest = (doc.parent / file_part).resolve() if file_part else doc
            if not dest.exists():
                problems.append(f"{doc.name}: link {target}: {file_part} does not exist")
            elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
                problems.append(f"{doc.name}: link {target}: no heading #{anchor} in {dest.name}")
    assert not problems, "\n".join(problems)


def _defines(source: str, name: str) -> bool:
    return re.search(rf"^\s*(def|class)\s+{re.escape(name)}\b|^{re.escape(name)}\s*[:=]", source, re.M) is not None


def test_every_named_repository_file_and_code_reference_exists():
    """Backticked repository paths exist (globs match something); `path.py:name` (or
    `path.py:Class.method`) names a def, class or module-level assignment in that file."""
    dirs = "|".join(map(re.escape, REPO_DIRS))
    problems = []
    for doc in DOCS:
        for line in code_lines(doc_text(doc)):
            for path in re.findall(rf"(?<![\w./-])((?:{dirs})[\w./*-]*)", line):
                path = path.rstrip(".")
                if re.search(r"\.\w+$|/$", path) and not glob.glob(str(ROOT / path)):
                    problems.append(f"{doc.name}: {path} does not exist")
            for path, names in re.findall(r"([\w/]+\.py):([A-Za-z_][\w.]*)", line):
                full = ROOT / path if (ROOT / path).exists() else ROOT / "momentba_plugin" / path
                if not full.is_file():
                    problems.append(f"{doc.name}: {path} does not exist")
                    continue
                source = full.read_text()
                problems += [f"{doc.name}: {path} has no {n}" for n in names.split(".") if not _defines(source, n)]
    assert not problems, "\n".join(sorted(set(problems)))


def test_docs_describe_the_software_not_the_work():
    hits = [f"{doc.name}:{i}: {line.strip()}" for doc in DOCS
            for i, line in enumerate(doc_text(doc).splitlines(), 1) if WORK_NOTES.search(line)]
    assert not hits, "\n".join(hits)


def repeated_passages(text: str, lines: int = 5, min_chars: int = 300) -> list[tuple[int, int]]:
    """(first line, repeat line), 1-based, of every run of `lines` lines (at least `min_chars`
    characters) that appears a second time in `text`: a paragraph pasted twice."""
    all_lines = text.splitlines()
    first_seen: dict[str, int] = {}
    repeats = []
    for i in range(len(all_lines) - lines + 1):
        passage = "\n".join(all_lines[i:i + lines])
        if len(passage) < min_chars:
            continue
        if passage in first_seen:
            repeats.append((first_seen[passage] + 1, i + 1))
        else:
            first_seen[passage] = i
    return repeats


def test_no_doc_repeats_a_passage():
    hits = [f"{doc.relative_to(ROOT)}: lines {a} and {b}"
            for doc in DOCS for a, b in repeated_passages(doc_text(doc))[:1]]
    assert not hits, "a passage appears twice:\n" + "\n".join(hits)


def test_the_repeat_check_catches_a_pasted_paragraph():
    paragraph = "\n".join(f"line {k} of a paragraph long enough to count as a passage here" for k in range(6))
    assert repeated_passages(f"{paragraph}\n\nother text\n\n{paragraph}") == [(1, 10), (2, 11)]
    assert repeated_passages(f"{paragraph}\n\nother text") == []


#: a hex word of 7-40 characters with a letter and a digit, not part of a number, path or name
COMMIT_LIKE = re.compile(r"(?<![.\w/-])(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}(?![\w/-])")
#: commits of other projects that the docs name (pyslam's tested commits)
OTHER_PROJECTS_COMMITS = ("8a7b88b", "e7a0628")


def commits_of_another_history() -> set[str]:
    """The commits of docs/evaluation.md's table "Commits named in these docs" (first column)."""
    text = doc_text(ROOT / "docs" / "evaluation.md").split("## Commits named in these docs", 1)[1]
    return {h for line in text.splitlines() if line.startswith("| ")
            for h in re.findall(r"[0-9a-f]{7}", line.split("|")[1])}


def test_every_named_commit_is_in_the_history_or_explained():
    """Every commit-like word in the docs resolves to a commit of this repository, is pyslam's, or
    is listed (with where its code is now) in docs/evaluation.md's table of other-history commits."""
    if (ROOT / ".git").exists() is False:
        pytest.skip("not a git checkout")
    import subprocess

    listed = commits_of_another_history()
    assert {"a025b31", "8154235"} <= listed  # the table parses
    missing = []
    for doc in DOCS + [ROOT / "adapters" / "pyslam" / "README.md"]:
        for word in sorted(set(COMMIT_LIKE.findall(doc_text(doc)))):
            if word[:7] in listed or word.startswith(OTHER_PROJECTS_COMMITS):
                continue
            found = subprocess.run(["git", "-C", str(ROOT), "cat-file", "-e", f"{word}^{{commit}}"],
                                   capture_output=True).returncode == 0
            if not found:
                missing.append(f"{doc.relative_to(ROOT)}: {word}")
    assert not missing, "commits named in the docs but not in the history:\n" + "\n".join(missing)


def test_readme_is_short():
    assert len((ROOT / "README.md").read_bytes()) <= 13_000


# ------------------------------------------------------------------------ generated and executed parts
def test_headline_table_is_the_generated_one():
    """The README's headline table is the first table of docs/results.md (eval/write_results.py)."""
    wr = load_script("eval/write_results.py")
    readme = doc_text(ROOT / "README.md")
    start, end = readme.index(wr.HEADLINE_BEGIN), readme.index(wr.HEADLINE_END)
    shared = doc_text(ROOT / "docs" / "results.md").split("\n## ")[1]
    assert readme[start:end + len(wr.HEADLINE_END)] == wr.headline_block(wr.first_table(shared))


def readme_example() -> str:
    text = doc_text(ROOT / "README.md")
    marker = "<!-- this block is executed by tests/test_docs.py -->"
    return FENCE.search(text, text.index(marker)).group(1)


def test_readme_python_example_runs(capsys):
    """The README's API example: tracks, solves a BA that lowers the cost, and gives a finite,
    non-zero gradient through ba_layer."""
    ns: dict = {}
    exec(compile(readme_example(), "README.md example", "exec"), ns)
    assert ns["n"] >= 50
    res = ns["res"]
    assert res.cost_final < 0.1 * res.cost_initial
    grad = ns["info"].grad.numpy()
    assert np.isfinite(grad).all() and np.abs(grad).max() > 0
    assert "points, cost" in capsys.readouterr().out


def test_api_reference_builds(tmp_path):
    pytest.importorskip("pdoc", reason="the docs extra (pip install -e .[docs]; make installs it)")
    build_api = load_script("docs/build_api.py")
    index = build_api.build(tmp_path)
    assert index.is_file()
    ba_page = (tmp_path / "momentba_plugin" / "ba.html").read_text()
    assert "solve_ba" in ba_page and "ba_layer" in ba_page and "implicit differentiation" in ba_page
    assert (tmp_path / "momentba_plugin" / "covariance" / "moments.html").is_file()  # every module has a page
