"""The README and docs/: every relative link and image resolves, the README stays short and for users."""
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
MODEL_CARD = ROOT / "assets" / "default-model" / "README.md"
DOC_FILES = [README, MODEL_CARD, *sorted((ROOT / "docs").rglob("*.md"))]
FRESH_MACHINE = "python3 -m venv .venv && . .venv/bin/activate && pip install -q -r requirements.txt && python app.py"
TESTS = "pip install -q -r requirements.txt && python -m pytest -q"

FENCE = re.compile(r"^```.*?^```", re.S | re.M)
INLINE_CODE = re.compile(r"`[^`\n]*`")
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HTML_SRC = re.compile(r"<(?:img|a)\b[^>]*?\b(?:src|href)=\"([^\"]+)\"", re.I)
ISSUE_REF = re.compile(r"\bissues?\s*#?\s*\d+", re.I)


def prose(text: str) -> str:
    """The text without fenced blocks, indented code lines and inline code (links there are not links)."""
    text = FENCE.sub("", text)
    lines = [line for line in text.splitlines() if not line.startswith(("    ", "\t"))]
    return INLINE_CODE.sub("", "\n".join(lines))


def links(text: str) -> list[str]:
    """Every link and image target in markdown text, in order."""
    body = prose(text)
    return LINK.findall(body) + HTML_SRC.findall(body)


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    heading = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip())
    return re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """The anchors of a markdown file's headings (repeats get -1, -2, ... as on GitHub)."""
    counts: dict[str, int] = {}
    found = set()
    for line in FENCE.sub("", path.read_text(encoding="utf-8")).splitlines():
        match = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if match:
            base = slug(match.group(1))
            found.add(f"{base}-{counts[base]}" if base in counts else base)
            counts[base] = counts.get(base, 0) + 1
    return found


def broken_links(path: Path, root: Path = ROOT) -> list[str]:
    """Relative links of one file that name no file under root (or no heading), as 'target: why'."""
    problems = []
    for target in links(path.read_text(encoding="utf-8")):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I):  # http:, https:, mailto:
            continue
        file_part, _, anchor = target.partition("#")
        resolved = (path.parent / file_part).resolve() if file_part else path
        if root not in resolved.parents and resolved != root:
            problems.append(f"{target}: outside the repository")
        elif not resolved.exists():
            problems.append(f"{target}: no such file")
        elif anchor and resolved.suffix == ".md" and anchor not in anchors(resolved):
            problems.append(f"{target}: no heading with anchor #{anchor}")
    return problems


def test_link_parser_finds_links_images_and_anchors_and_skips_code():
    text = ("See [a](docs/a.md#x-y), ![img](docs/images/p.png) and [b][c](x.md).\n"
            "`[not](code.md)`\n\n    python -m x [--opt](nope.md)\n\n```\n[no](fence.md)\n```\n"
            '<img src="pic.png">\n')
    assert links(text) == ["docs/a.md#x-y", "docs/images/p.png", "x.md", "pic.png"]
    assert slug("Samples × steps at the same cost") == "samples--steps-at-the-same-cost"
    assert slug("The analytic Gaussian model: the honest picture") == "the-analytic-gaussian-model-the-honest-picture"
    assert slug("What `mu0(x_t)` is") == "what-mu0x_t-is"


def test_broken_link_is_reported(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "index.md").write_text("# Index\n\n## Part two\n", encoding="utf-8")
    page = tmp_path / "docs" / "page.md"
    page.write_text("# Title\n\n[ok](index.md#part-two) [gone](missing.md) [bad](index.md#no-such-heading) "
                    "[self](#title) [up](../../x.md) ![pic](images/none.png)\n", encoding="utf-8")
    assert broken_links(page, root=tmp_path.resolve()) == [
        "missing.md: no such file", "index.md#no-such-heading: no heading with anchor #no-such-heading",
        "../../x.md: outside the repository", "images/none.png: no such file"]


@pytest.mark.parametrize("path", DOC_FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_and_image_resolves(path):
    assert broken_links(path) == []


@pytest.mark.parametrize("path", DOC_FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_internal_issue_numbers(path):
    hits = [line.strip() for line in path.read_text(encoding="utf-8").splitlines() if ISSUE_REF.search(line)]
    assert hits == []


def test_readme_is_short_and_has_the_two_commands():
    text = README.read_text(encoding="utf-8")
    lines = text.splitlines()
    assert len(lines) <= 200, f"README.md has {len(lines)} lines"
    stripped = {line.strip() for line in lines}
    assert FRESH_MACHINE in stripped
    assert TESTS in stripped
    assert lines[0] == "---" and "app_file: app.py" in lines[:10]  # the Hugging Face Spaces front matter
    assert "python -m pytest -q -m slow" in text


def test_docs_index_lists_the_pages_and_the_readme_links_the_index():
    assert "docs/index.md" in links(README.read_text(encoding="utf-8"))
    listed = {(ROOT / "docs" / t.partition("#")[0]).resolve()
              for t in links((ROOT / "docs" / "index.md").read_text(encoding="utf-8"))}
    for name in ("cli", "library", "engine", "world", "novel", "analysis", "evaluation", "exploration", "app"):
        assert (ROOT / "docs" / f"{name}.md").resolve() in listed, name
