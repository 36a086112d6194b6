"""The README and docs/*.md read as documentation, not as a lab notebook: no host letters, no
narration of when or in which session a figure was taken, no commit hashes (git keeps the history;
a figure carries the host line ``speed.host.describe`` prints)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

pytestmark = pytest.mark.core

ROOT = Path(__file__).resolve().parent.parent

# Case-insensitive, except the host letter itself: "host C" and "Host C" are diary, "a host a
# process runs on" is not.
_LETTER = r"(?-i:[A-D])"
DIARY_PATTERNS = [
    rf"\bhosts? {_LETTER}\b",
    rf"\bhost {_LETTER}['’]s\b",
    rf"\bhosts {_LETTER} and {_LETTER}\b",
    r"\bthis session\b",
    r"\bquieter hour\b",
    r"\bthe build before\b",
    r"\ban hour (earlier|later|before)\b",
    r"\bprevious(ly)? (build|run|session)\b",
    r"\bwe tried\b",
    r"\bwas dropped\b",
    r"\byesterday\b",
    r"\bsession\b",
    # a commit hash: 7 to 40 hex digits with at least one digit and one letter a-f, so that
    # neither a number (1099511627776) nor a word (decade, faced) counts
    r"\b(?=[0-9a-f]*[0-9])(?=[0-9a-f]*[a-f])[0-9a-f]{7,40}\b",
]
_DIARY = [re.compile(p, re.IGNORECASE) for p in DIARY_PATTERNS]


def diary_hits(text: str, name: str) -> list[str]:
    """``name:line: phrase`` for every diary phrase in ``text``."""
    hits = []
    for number, line in enumerate(text.splitlines(), 1):
        for pattern in _DIARY:
            hits += [f"{name}:{number}: {m.group(0)}" for m in pattern.finditer(line)]
    return hits


def _docs() -> list[Path]:
    return [ROOT / "README.md", ROOT / "CONTRIBUTING.md", *sorted((ROOT / "docs").glob("*.md"))]


def test_docs_hold_no_diary_phrases():
    files = _docs()
    assert len(files) > 1, files
    hits = [h for path in files for h in diary_hits(path.read_text(encoding="utf-8"), str(path.relative_to(ROOT)))]
    assert len(hits) == 0, "diary phrases in the docs:\n" + "\n".join(hits)


def test_the_checker_finds_each_kind_of_diary_phrase():
    doc = ("The forward took 9.2 s on host C.\n"
           "Host A's figures, and those of hosts A and B,\n"
           "were taken in a quieter hour, this session, than the build before (2f9c067).\n"
           "A host a benchmark ran on is named by its host line; the heap holds 1099511627776 bytes.\n")
    hits = diary_hits(doc, "doc.md")
    assert "doc.md:1: host C" in hits
    assert "doc.md:2: Host A" in hits and "doc.md:2: hosts A and B" in hits
    assert {"doc.md:3: quieter hour", "doc.md:3: this session", "doc.md:3: the build before",
            "doc.md:3: 2f9c067"} <= set(hits)
    assert not [h for h in hits if h.startswith("doc.md:4:")], hits


_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def broken_links(text: str, base: Path) -> list[str]:
    """The relative link and image targets in markdown ``text`` that do not exist below ``base``
    (web addresses and in-page anchors are not checked)."""
    targets = (m.group(1).split("#")[0] for m in _LINK.finditer(text))
    return [t for t in targets if t and "://" not in t and not t.startswith("mailto:") and not (base / t).exists()]


def test_every_relative_link_and_picture_in_the_docs_exists():
    missing = [f"{path.relative_to(ROOT)}: {t}" for path in _docs()
               for t in broken_links(path.read_text(encoding="utf-8"), path.parent)]
    assert not missing, missing
    assert broken_links("![a](docs/none.png) [b](README.md) [c](https://x.org/y.png) [d](#top)", ROOT) == ["docs/none.png"]
