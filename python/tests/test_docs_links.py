"""The documentation's links: every relative link in README.md and docs/*.md names a file of the
repository, and every ``#anchor`` a heading of its target (GitHub's heading slugs). Standard library
only, so it runs wherever the tests run."""

from __future__ import annotations

import re
import subprocess
import unicodedata
from pathlib import Path

import pytest
from conftest import REPO, require_path

DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("**/*.md")), REPO / "bindings/python/README.md"]

FENCE = re.compile(r"^ {0,3}(`{3,}|~{3,})")
HEADING = re.compile(r"^ {0,3}(#{1,6})[ \t]+(.*?)[ \t]*#*[ \t]*$")
CODE_SPAN = re.compile(r"(`+)(.+?)\1")
# [text](target "title") and ![alt](target); the text may hold one level of brackets ([`x`][y] style
# text inside links is rare; a bracket pair inside is allowed).
INLINE_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*<?([^)\s>]*)>?(?:\s+\"[^\"]*\")?\s*\)")
REFERENCE_DEF = re.compile(r"^ {0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+.*)?$")
HTML_LINK = re.compile(r"<a\s[^>]*href=\"([^\"]+)\"", re.IGNORECASE)
HTML_ANCHOR = re.compile(r"<a\s[^>]*(?:name|id)=\"([^\"]+)\"", re.IGNORECASE)
EXTERNAL = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")  # http:, https:, mailto:, ...


def prose_lines(text: str) -> list[tuple[int, str]]:
    """(line number, line) outside fenced code blocks."""
    out: list[tuple[int, str]] = []
    fence: str | None = None
    for n, line in enumerate(text.splitlines(), 1):
        m = FENCE.match(line)
        if fence is None and m:
            fence = m.group(1)[0] * len(m.group(1))
            continue
        if fence is not None:
            if line.strip().startswith(fence) and set(line.strip()) <= {fence[0]}:
                fence = None
            continue
        out.append((n, line))
    return out


def slug(heading: str) -> str:
    """GitHub's anchor for a heading's text: the rendered text lower-cased, punctuation other than
    ``-`` and ``_`` removed, spaces turned into ``-``."""
    text = CODE_SPAN.sub(lambda m: m.group(2), heading)
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", text)  # links render as their text
    text = re.sub(r"<[^>]+>", "", text)  # inline HTML renders as its content
    text = re.sub(r"(\*+)(.+?)\1", r"\2", text)  # emphasis
    text = text.strip().lower()
    kept = "".join(
        c for c in text if c in " -_" or unicodedata.category(c)[0] in "LN" or unicodedata.category(c) == "Mn"
    )
    return kept.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every anchor a Markdown file defines: heading slugs (repeats get -1, -2, ...) and HTML ids."""
    seen: dict[str, int] = {}
    out: set[str] = set()
    for _, line in prose_lines(path.read_text(encoding="utf-8")):
        m = HEADING.match(line)
        if m:
            s = slug(m.group(2))
            k = seen.get(s, 0)
            seen[s] = k + 1
            out.add(s if k == 0 else f"{s}-{k}")
        out.update(HTML_ANCHOR.findall(line))
    return out


def links(path: Path) -> list[tuple[int, str]]:
    """(line number, target) of every link in the prose of ``path`` (code is not searched)."""
    out: list[tuple[int, str]] = []
    for n, line in prose_lines(path.read_text(encoding="utf-8")):
        plain = CODE_SPAN.sub(lambda m: " " * len(m.group(0)), line)
        out.extend((n, t) for t in INLINE_LINK.findall(plain))
        out.extend((n, t) for t in HTML_LINK.findall(plain))
        m = REFERENCE_DEF.match(plain)
        if m:
            out.append((n, m.group(1)))
    return out


def broken_links(files: list[Path], root: Path) -> list[str]:
    """One line per link that names a missing file, leaves ``root``, or names a missing anchor."""
    problems: list[str] = []
    root = root.resolve()
    cache: dict[Path, set[str]] = {}
    for doc in files:
        for n, target in links(doc):
            where = f"{doc.relative_to(root)}:{n}: {target}"
            if not target or EXTERNAL.match(target):
                continue
            file_part, _, fragment = target.partition("#")
            dest = (doc.parent / file_part).resolve() if file_part else doc.resolve()
            if not dest.is_relative_to(root):
                problems.append(f"{where}: points outside the repository")
                continue
            if not dest.exists():
                problems.append(f"{where}: no such file")
                continue
            if fragment:
                if dest.suffix.lower() != ".md" or dest.is_dir():
                    problems.append(f"{where}: an anchor into a file that is not Markdown")
                    continue
                if dest not in cache:
                    cache[dest] = anchors(dest)
                if fragment not in cache[dest]:
                    problems.append(f"{where}: no heading with the anchor #{fragment} in {dest.name}")
    return problems


def test_slugs_follow_github() -> None:
    assert slug("The two commands") == "the-two-commands"
    assert slug("Devices: `--device`, the device path (`--warp graph`)") == (
        "devices---device-the-device-path---warp-graph"
    )
    assert slug("Our weights (`models/`)") == "our-weights-models"
    assert slug("How `photo_ft4` was made") == "how-photo_ft4-was-made"
    assert slug("Which CPU runs what: AVX-512, AVX2") == "which-cpu-runs-what-avx-512-avx2"
    assert slug("See [the CLI](docs/cli.md) **now**") == "see-the-cli-now"


def test_the_checker_finds_missing_files_and_anchors(tmp_path: Path) -> None:
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "a.md").write_text("# Title\n\n## Same\n\n## Same\n\n```\n# not a heading\n```\n")
    readme = tmp_path / "README.md"
    readme.write_text(
        "[ok](docs/a.md) [ok](docs/a.md#title) [ok](docs/a.md#same-1) [ok](#top) [web](https://example.org/x)\n"
        "[gone](docs/b.md) [bad](docs/a.md#nope) [code](docs/a.md#not-a-heading) [out](../elsewhere.md)\n"
        "`[in code](docs/none.md)`\n\n```\n[in a block](docs/none.md)\n```\n\n"
        '<a name="top"></a>\n[ref]: docs/c.md\n'
    )
    found = broken_links([readme, tmp_path / "docs" / "a.md"], tmp_path)
    assert [p.split(": ", 1)[1] for p in found] == [
        "docs/b.md: no such file",
        "docs/a.md#nope: no heading with the anchor #nope in a.md",
        "docs/a.md#not-a-heading: no heading with the anchor #not-a-heading in a.md",
        "../elsewhere.md: points outside the repository",
        "docs/c.md: no such file",
    ], found


def test_readme_and_docs_links_resolve() -> None:
    files = [f for f in DOCS if f.is_file()]
    assert REPO / "README.md" in files
    problems = broken_links(files, REPO)
    assert not problems, "broken links in the documentation:\n" + "\n".join(problems)


def test_every_command_line_option_is_in_the_cli_page() -> None:
    exe = require_path(REPO / "target" / "release" / "cdsmvs-run", "cargo build --release")
    page = (REPO / "docs" / "cli.md").read_text(encoding="utf-8")
    missing = []
    for command in ([], ["estimate"], ["fuse"], ["models", "get"], ["models", "list"]):
        help_text = subprocess.run(
            [str(exe), *command, "--help"], check=True, capture_output=True, text=True
        ).stdout
        options = set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", help_text)) - {"--help", "--version"}
        for option in sorted(options):
            if not re.search(rf"`{re.escape(option)}(?![a-z0-9-])", page):
                missing.append(f"cdsmvs-run {' '.join(command)} {option}".replace("  ", " "))
    assert not missing, "options missing from docs/cli.md:\n" + "\n".join(missing)


if __name__ == "__main__":
    raise SystemExit(pytest.main([__file__, "-q"]))
