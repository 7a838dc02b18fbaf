"""The documentation a newcomer reads: generated parts current, links that resolve inside the
repository, no project diary, and no number in prose that nothing checks."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from conftest import REPO

from tracklmm import docs
from tracklmm.report import paper

PAGES = docs.pages(REPO)
README_MAX_LINES = 250


def _text(page: Path) -> str:
    return page.read_text()


def test_the_pages_are_there_and_the_readme_is_a_front_page():
    names = {page.relative_to(REPO).as_posix() for page in PAGES}
    for page in (
        "quickstart",
        "method",
        "real-data",
        "ablations",
        "scaling-out",
        "asking-and-serving",
        "params",
        "reliability",
        "performance",
        "development",
    ):
        assert f"docs/{page}.md" in names, page
    readme = _text(REPO / "README.md")
    assert len(readme.splitlines()) <= README_MAX_LINES
    for page in names - {"README.md"}:
        if page.startswith("docs/"):
            assert f"]({page})" in readme, f"README.md does not link {page}"


def test_every_generated_block_is_what_its_files_say():
    assert docs.stale(REPO) == [], "run python -m tracklmm.docs"
    assert docs.main(["--check"]) == 0
    blocks = {match.group("name") for page in PAGES for match in docs.BLOCK.finditer(_text(page))}
    assert blocks == set(docs.RENDERERS), blocks  # each renderer is shown somewhere, no unknown block


def test_an_edited_block_is_stale(tmp_path):
    page = REPO / "docs" / "params.md"
    text = _text(page)
    row = next(line for line in text.splitlines() if line.startswith("| `tracking.tracker.max_age`"))
    assert docs.refreshed(text.replace(row + "\n", ""), REPO) == text  # a removed row comes back


def test_the_params_reference_has_every_key_of_the_schema_with_a_meaning():
    text = _text(REPO / "docs" / "params.md")
    keys = [key for key, _ in docs.schema_keys()]
    assert len(keys) > 100
    missing = [key for key in keys if f"| `{key}` |" not in text]
    assert missing == []
    meanings = docs.meanings(REPO)
    assert [key for key in keys if not meanings[key]] == [], "give the key a Field(description=) in config.py"
    assert docs.missing_keys(text.replace("| `evaluation.judge_cache` |", "| `x` |")) == ["evaluation.judge_cache"]


LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)|<img[^>]+src=\"([^\"]+)\"")


def _links(text: str) -> list[str]:
    text = _prose_and_tables(text, keep_generated=True)
    return [a or b for a, b in LINK.findall(text)]


def test_every_relative_link_resolves_inside_the_repository():
    for page in PAGES:
        text = _text(page)
        assert "../shared" not in text and "/work/" not in text, page
        for target in _links(text):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue
            path = (page.parent / target.split("#", 1)[0]).resolve()
            assert path.is_relative_to(REPO), (page.name, target)
            assert path.exists(), (page.name, target)


DIARY = re.compile(
    r"\bissues? #?\d+|\bsessions? \d+|\b(?:this|last|previous|next|earlier|each) (?:round|session)s?\b"
    r"|\bthis host today\b|\bsince the previous\b",
    re.I,
)


def test_nothing_in_the_docs_says_how_the_project_was_developed():
    for page in PAGES:
        found = DIARY.findall(_text(page))
        assert not found, (page.name, found)


# --- numbers in prose ------------------------------------------------------------------------
FENCE = re.compile(r"^```.*?^```", re.S | re.M)
COMMENT = re.compile(r"<!--.*?-->", re.S)
INLINE_CODE = re.compile(r"`[^`\n]*`")
LINK_TARGET = re.compile(r"\]\([^)]*\)")
NUMBER = re.compile(r"(?<![\w.\-/+])(?:\d+\.\d+(?:\s?%)?|\d+\s?%)(?![\w.])")


def _prose_and_tables(text: str, *, keep_generated: bool = False) -> str:
    """The page without its code, its comments and (unless kept) its generated blocks."""
    if not keep_generated:
        text = docs.BLOCK.sub("", text)
    return COMMENT.sub(" ", FENCE.sub(" ", text))


def _prose(text: str) -> str:
    return " ".join(LINK_TARGET.sub("]", INLINE_CODE.sub(" ", _prose_and_tables(text))).split())


def _metric(path: str, *keys: str | int):
    value = json.loads((REPO / path).read_text())
    for key in keys:
        value = value[key]
    return value


def _summary(variant: str, *keys):
    return _metric("metrics/report.json", "rows", variant, *keys)


# Every decimal number or percentage in the prose of README.md and docs/ (outside code and
# generated blocks) sits inside one of these phrases, each rendered here from the file it cites.
CLAIMS: list[tuple[str, str]] = [
    (
        "README.md",
        "Match F1 is at most {:.1f} %".format(
            max(_summary(v, "match", "f1_mean") for v in ("image", "video", "tracks"))
        ),
    ),
    (
        "README.md",
        "the image model by {:.3f} of accuracy".format(
            _summary("tracks", "by_kind", "moving status", "unfiltered", "accuracy")
            - _summary("image", "by_kind", "moving status", "unfiltered", "accuracy")
        ),
    ),
]


def test_every_claim_is_on_its_page():
    for name, phrase in CLAIMS:
        assert phrase in _prose(_text(REPO / name)), (name, phrase)


def test_no_number_in_prose_that_nothing_checks():
    for page in PAGES:
        name = page.relative_to(REPO).as_posix()
        prose = _prose(_text(page))
        for phrase in (phrase for page_name, phrase in CLAIMS if page_name == name):
            prose = prose.replace(phrase, " ")
        unchecked = NUMBER.findall(prose)
        assert not unchecked, (name, unchecked, "render it from its file, or add the phrase to CLAIMS")


def test_the_number_check_finds_a_stale_number():
    assert NUMBER.findall(_prose("Tracking reaches AMOTA 0.82 and a recall of 88 % (`0.9` in code).")) == [
        "0.82",
        "88 %",
    ]
    assert NUMBER.findall(_prose("<!-- x:begin -->\n0.5\n<!-- x:end -->\n`v1.0` 2 Hz, 1600 x 900")) == []


def test_the_paper_block_is_the_papers_table():
    text = paper.render()
    assert "| val | ours | 0.818 | 67.090 | 0.730 | 0.734 | 0.140 | 43.500 | 0.611 |" in text
    assert "| test | ours | 0.596 | 58.438 | 0.724 | 0.721 | 0.044 | 35.730 | 0.515 |" in text


@pytest.mark.parametrize("page", [p.relative_to(REPO).as_posix() for p in PAGES])
def test_each_page_has_a_title(page):
    assert _text(REPO / page).startswith("# "), page
