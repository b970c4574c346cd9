"""The docs stay true to the repo: every relative link `[text](path#anchor)` in the README, docs/
and the model cards names a file and, with an anchor, a heading of it (GitHub's slugs); every
`langtable SUB --flag` and `python -m MODULE --flag` they quote is a flag that command has, and
a quoted command that gives one of its command's required flags gives them all (`langtable eval
--policy P ...` pasted without `--out` is refused); every table's separator row has as many
columns as its header."""

from __future__ import annotations

import contextlib
import functools
import importlib
import io
import re
from pathlib import Path

import pytest

from langtable.cli import SUBCOMMANDS

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted([ROOT / "README.md", *ROOT.glob("docs/*.md"), *ROOT.glob("model/checkpoints/*/*.md")])
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^(```|~~~)")
FLAG = re.compile(r"(?<![\w-])(--[a-z][a-z0-9-]*)")
COMMAND = re.compile(r"(langtable [a-z-]+|python -m [a-z_.]+)")
SUBS = re.compile(r"\{([a-z-]+(?:,[a-z-]+)+)\} \.\.\.")  # argparse's usage of subcommands, not of choices
# every module with a command line (`def main(argv`): each runs as `python -m MODULE`
MODULES = sorted(".".join(f.relative_to(ROOT).with_suffix("").parts)
                 for pkg in ("langtable", "data", "model", "eval") for f in (ROOT / pkg).glob("*.py")
                 if "def main(argv" in f.read_text(encoding="utf-8") and f.name != "cli.py")


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, markup and punctuation dropped, spaces to '-'."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link in a heading keeps its text
    text = text.replace("`", "").strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def prose_lines(path: Path) -> list[str]:
    """The file's lines outside fenced code blocks (a '#' comment there is not a heading)."""
    out, fenced = [], False
    for line in path.read_text(encoding="utf-8").splitlines():
        if FENCE.match(line.strip()):
            fenced = not fenced
        elif not fenced:
            out.append(line)
    return out


@functools.cache  # a file is the target of many links
def anchors(path: Path) -> frozenset[str]:
    """Every heading's anchor in a markdown file; repeats get -1, -2, ... as on GitHub."""
    seen: dict[str, int] = {}
    for line in prose_lines(path):
        m = re.match(r"#{1,6}\s+(.*)", line)
        if m:
            base = slug(m.group(1))
            n = seen.get(base, 0)
            seen[base] = n + 1
            if n:
                seen[f"{base}-{n}"] = 1
    return frozenset(seen)


def _shown(path: Path) -> str:
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def broken_links(path: Path) -> list[str]:
    """The relative links of one file that name no file, or no heading of it."""
    bad = []
    for line in prose_lines(path):
        for target in LINK.findall(line):
            if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
                continue
            file_part, _, anchor = target.partition("#")
            dest = (path.parent / file_part).resolve() if file_part else path
            if not dest.exists():
                bad.append(f"{target}: no file {_shown(dest)}")
            elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
                bad.append(f"{target}: no heading #{anchor} in {_shown(dest)}")
    return bad


def test_slug_follows_github():
    assert slug("Results: the paper's table") == "results-the-papers-table"
    assert slug("Is the plateau capacity? A policy twice as wide") == "is-the-plateau-capacity-a-policy-twice-as-wide"
    assert slug("`langtable demo`") == "langtable-demo"
    assert slug("Speed: where the rest of `small`'s step goes") == "speed-where-the-rest-of-smalls-step-goes"


def test_checker_finds_a_broken_link(tmp_path):
    doc = tmp_path / "a.md"
    doc.write_text("# Top\n## Top\n[ok](#top-1) [self](#top) [gone](#nowhere) [file](b.md)\n"
                   "```\n# not a heading\n[in code](#ignored)\n```\n")
    assert broken_links(doc) == [f"#nowhere: no heading #nowhere in {doc}", f"b.md: no file {tmp_path / 'b.md'}"]


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_links_resolve(path):
    assert broken_links(path) == []


def command_flags() -> dict[str, set[str]]:
    """{"langtable eval": {"--policy", ...}, "python -m eval.run": {...}, ...}: each command's
    flags, read from its own --help."""
    modules = {f"langtable {name}": mod for name, (mod, _) in SUBCOMMANDS.items()}
    modules |= {f"python -m {mod}": mod for mod in MODULES}
    def help_text(main, argv):
        text = io.StringIO()
        with contextlib.redirect_stdout(text), contextlib.suppress(SystemExit):
            main(argv)
        return text.getvalue()

    out = {}
    for command, mod in modules.items():
        main = importlib.import_module(mod).main
        text = help_text(main, ["--help"])
        # a command with subcommands ("usage: ... {misplace,noise} ..."): their flags count too
        subs = SUBS.search(text.split("\n\n")[0])
        for sub in subs.group(1).split(",") if subs else ():
            text += help_text(main, [sub, "--help"])
        out[command] = set(FLAG.findall(text))
    return out


def unknown_flags(text: str, flags: dict[str, set[str]]) -> list[str]:
    """'langtable SUB --flag' for every flag quoted after a command that the command lacks; a
    quoted command ends at a backtick, a pipe, '&&', ';' or the next command; backslash line
    continuations are joined first."""
    bad = []
    for line in re.sub(r"\\\n\s*", " ", text).splitlines():
        for m in COMMAND.finditer(line):
            command = m.group(1)
            quoted = line[: m.start()].rstrip().endswith("`") or not line[: m.start()].strip()
            if command.startswith("langtable ") and command not in flags:
                if quoted and command != "langtable --help":  # prose may say "langtable is ..."
                    bad.append(f"{command}: no such subcommand")
                continue
            known = flags.get(command)
            if known is None:  # `python -m` of a module that is not ours (json.tool, pip)
                continue
            rest = re.split(r"`|&&|\||;|langtable |python -m ", line[m.end():])[0]
            bad += [f"{command} {f}" for f in FLAG.findall(rest) if f not in known]
    return bad


@pytest.fixture(scope="module")
def flags():
    return command_flags()


def logical_lines(text: str) -> list[str]:
    """The doc's lines as a reader pastes them: backslash continuations joined, a prose paragraph
    (where an inline command may wrap) as one line, code blocks and table rows line by line."""
    out, fenced, para = [], False, []
    for line in re.sub(r"\\\n\s*", " ", text).splitlines():
        if FENCE.match(line.strip()) or fenced or not line.strip() or line.lstrip().startswith("|"):
            if para:
                out.append(" ".join(para))
                para = []
            if FENCE.match(line.strip()):
                fenced = not fenced
            elif line.strip():
                out.append(line)
        else:
            para.append(line.strip())
    return out + ([" ".join(para)] if para else [])


def required_flags() -> dict[str, set[str]]:
    """{"langtable eval": {"--policy", "--out"}, ...}: the flags each subcommand's usage line
    shows outside brackets (argparse's required options)."""
    out = {}
    for name, (mod, _) in SUBCOMMANDS.items():
        text = io.StringIO()
        with contextlib.redirect_stdout(text), contextlib.suppress(SystemExit):
            importlib.import_module(mod).main(["--help"])
        usage, depth, flat = text.getvalue().split("\n\n")[0], 0, []
        for ch in usage:
            depth += (ch == "[") - (ch == "]")
            flat.append(ch if depth == 0 and ch != "]" else " ")
        out[f"langtable {name}"] = set(FLAG.findall("".join(flat)))
    return out


def incomplete_commands(text: str, required: dict[str, set[str]]) -> list[str]:
    """'langtable SUB: missing --x' for each quoted command that gives some of its required flags,
    or two or more flags in all, but not every required one (a mention of one option,
    `langtable eval --escape T`, is left alone)."""
    bad = []
    for line in logical_lines(text):
        for m in COMMAND.finditer(line):
            need = required.get(m.group(1), set())
            given = set(FLAG.findall(re.split(r"`|&&|\||;|langtable |python -m ", line[m.end():])[0]))
            if (given & need or len(given) >= 2) and need - given:
                bad.append(f"{m.group(1)}: missing {' '.join(sorted(need - given))}")
    return bad


@pytest.fixture(scope="module")
def required():
    return required_flags()


def test_incomplete_command_checker(required):
    assert required["langtable eval"] == {"--policy", "--out"}
    text = ("`langtable eval --policy P --tasks all\n--seeds 3` and `langtable eval --escape T`\n\n"
            "```bash\nlangtable eval --policy P \\\n    --out DIR\nlangtable train --data D --steps 3\n"
            "langtable eval --tasks all --seeds 3\n```\n")
    assert incomplete_commands(text, required) == ["langtable eval: missing --out", "langtable train: missing --out",
                                                   "langtable eval: missing --out --policy"]


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_quoted_commands_give_every_required_flag(path, required):
    assert incomplete_commands(path.read_text(encoding="utf-8"), required) == []


def test_every_subcommand_has_a_module():
    assert {mod for mod, _ in SUBCOMMANDS.values()} <= set(MODULES)


def test_flag_checker_finds_a_wrong_flag(flags):
    text = ("`langtable eval --policy P --episodes 5` and `langtable eval --polcy P`\n"
            "langtable train --data D \\\n    --stepz 3 && langtable demo --out x\n"
            "`langtable evaluate --x` `python -m model.widen SRC OUT --layers 6` `python -m json.tool --y`\n"
            "`python -m eval.perception noise P --per step --perr 2`\n"
            "the langtable package --is fine in prose\n")
    assert unknown_flags(text, flags) == ["langtable eval --polcy", "langtable train --stepz",
                                          "langtable evaluate: no such subcommand", "python -m eval.perception --perr"]


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_quoted_commands_use_real_flags(path, flags):
    assert unknown_flags(path.read_text(encoding="utf-8"), flags) == []


def cells(row: str) -> int:
    """Columns of a markdown table row: its unescaped pipes, less the outer two."""
    return len(re.findall(r"(?<!\\)\|", re.sub(r"`[^`]*`", "", row))) - 1


def misshapen_tables(path: Path) -> list[str]:
    """'line N of the prose: header has H columns, separator S' for every table whose separator
    disagrees with its header (N counts prose_lines, code blocks left out)."""
    lines = prose_lines(path)
    return [f"line {i + 1} of the prose: header has {cells(lines[i - 1])} columns, separator {cells(row)}"
            for i, row in enumerate(lines)
            if i and re.fullmatch(r"\|(\s*:?-+:?\s*\|)+", row.strip()) and cells(row) != cells(lines[i - 1])]


def test_table_checker_finds_a_wrong_separator(tmp_path):
    doc = tmp_path / "t.md"
    doc.write_text("| a | `b | c` |\n|---|---|\n\n| a | b |\n|---|---|---|\n")
    assert misshapen_tables(doc) == ["line 5 of the prose: header has 2 columns, separator 3"]


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_tables_are_well_formed(path):
    assert misshapen_tables(path) == []


def test_the_readmes_dataset_example_runs_on_a_small_dataset(tmp_path):
    """The Data section's "Reading a dataset from Python" block, run as it stands on a small
    generated dataset (its root path replaced), replays its episode to the bit."""
    import subprocess
    import sys

    from data import generate

    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    block = re.search(r"Reading a dataset from Python.*?```python\n(.*?)```", readme, re.S)
    assert block, "the README's dataset example is gone"
    code = block.group(1)
    assert 'root = "runs/data/default"' in code
    ds = tmp_path / "ds"
    assert generate.main(["--out", str(ds), "--episodes", "3", "--tasks", "block2block", "--blocks", "block4",
                          "--obs-size", "48x64", "--keep-failed", "--max-steps", "20", "--workers", "1",
                          "--quiet"]) == 0
    r = subprocess.run([sys.executable, "-c", code.replace('"runs/data/default"', repr(str(ds)))],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("1 shards;") and "steps, success" in r.stdout
