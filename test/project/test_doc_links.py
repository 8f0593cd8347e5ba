"""Every relative link in README.md and docs/ (pages, pictures, anchors) resolves (issue 26).

Links are read outside code (fenced blocks and inline code are skipped); an anchor must be a heading of
the target page as GitHub names it (lower case, punctuation other than ``-`` and ``_`` dropped, spaces
to ``-``, a repeated heading gets ``-1``, ``-2``, ...).
"""

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
LINK = re.compile(r"!?\[(?:[^\]\\]|\\.)*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
FENCE = re.compile(r"^(```|~~~)")


def _prose(text: str) -> list[str]:
    """The page's lines outside fenced code, with inline code removed."""
    lines, fenced = [], False
    for line in text.splitlines():
        if FENCE.match(line.lstrip()):
            fenced = not fenced
            continue
        if not fenced:
            lines.append(re.sub(r"`[^`]*`", "", line))
    return lines


def _slug(heading: str) -> str:
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)       # a link in a heading keeps its text
    text = text.replace("`", "").strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    """GitHub's heading anchors of a markdown page."""
    seen: dict[str, int] = {}
    names = set()
    fenced = False
    for line in page.read_text().splitlines():
        if FENCE.match(line.lstrip()):
            fenced = not fenced
            continue
        match = None if fenced else re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
        if match:
            slug = _slug(match.group(1))
            count = seen.get(slug, 0)
            seen[slug] = count + 1
            names.add(slug if count == 0 else f"{slug}-{count}")
    return names


def broken_links(page: Path) -> list[str]:
    """'target: why' for each relative link of the page that does not resolve."""
    problems = []
    for line in _prose(page.read_text()):
        for target in LINK.findall(line):
            if re.match(r"[a-z][a-z0-9+.-]*:", target):        # http:, https:, mailto:
                continue
            path, _, anchor = target.partition("#")
            resolved = (page.parent / path).resolve() if path else page
            if not resolved.exists():
                problems.append(f"{target}: no such file {resolved}")
            elif anchor and resolved.suffix == ".md" and anchor not in anchors(resolved):
                problems.append(f"{target}: no heading '#{anchor}' in {resolved.name}")
    return problems


def pages() -> list[Path]:
    return [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]


def test_every_relative_link_in_readme_and_docs_resolves():
    problems = {str(p.relative_to(REPO)): broken_links(p) for p in pages()}
    problems = {page: found for page, found in problems.items() if found}
    assert not problems, problems


def test_the_link_check_finds_a_missing_page_picture_and_anchor(tmp_path):
    (tmp_path / "other.md").write_text("# Other page\n## Two words `code`\n## Two words `code`\n")
    (tmp_path / "pic.png").write_bytes(b"")
    page = tmp_path / "page.md"
    page.write_text("[ok](other.md#two-words-code-1) ![ok](pic.png) [ok](#here) [web](https://x.invalid/a)\n"
                    "# Here\n`[skipped](nowhere.md)`\n```\n[skipped](nowhere.md)\n```\n"
                    "[gone](missing.md) ![gone](missing.png) [bad](other.md#nothing) [bad](#nothing)\n")
    found = broken_links(page)
    assert [problem.split(":")[0] for problem in found] == [
        "missing.md", "missing.png", "other.md#nothing", "#nothing"], found
