"""Every relative link and every repository path named in the documentation resolves.

The documentation (README, RESULTS.md, BENCHMARKS.md, docs/, the records under
docs/experiments/) points into results/ and benchmarks/results/ by path; a folder renamed
without its links would leave a reader at a dead end. Three kinds of reference are checked:
markdown links and images (relative to the file), their #anchors (against the target's
headings, slugged as GitHub does), and paths written in backticks that start at a top-level
folder of the repository (relative to the root; ``{a,b}`` alternatives and ``*`` globs are
expanded, and each alternative must match something).
"""

import itertools
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted(
    [ROOT / "README.md", ROOT / "RESULTS.md", ROOT / "BENCHMARKS.md"]
    + list((ROOT / "docs").rglob("*.md"))
    + list((ROOT / "benchmarks").glob("*.md"))
)
PATH_ROOTS = ("results/", "benchmarks/", "docs/", "src/", "tests/", "scripts/")

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
CODE = re.compile(r"`([^`\n]+)`")
FENCE = re.compile(r"^```.*?^```", re.S | re.M)
HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*#*\s*$", re.M)


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"`|\*\*|\*|_(?=\W)|(?<=\W)_", "", heading.strip().lower())
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    text = FENCE.sub("", path.read_text(encoding="utf-8"))
    seen: dict[str, int] = {}
    out = set()
    for heading in HEADING.findall(text):
        base = slug(heading)
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def expand(pattern: str) -> list[str]:
    """``a{b,c}d`` -> [abd, acd], for any number of brace groups (not nested)."""
    parts = re.split(r"\{([^{}]*)\}", pattern)
    choices = [[p] if i % 2 == 0 else p.split(",") for i, p in enumerate(parts)]
    return ["".join(c) for c in itertools.product(*choices)]


def resolves(path: str) -> bool:
    if any(ch in path for ch in "*?["):
        return any(ROOT.glob(path.rstrip("/")))
    return (ROOT / path).exists()


def code_paths(text: str) -> list[str]:
    """Backticked tokens that name a repository path (no spaces, no placeholders)."""
    out = []
    for token in CODE.findall(text):
        token = token.strip().rstrip(".,;:")
        if " " in token or not token.startswith(PATH_ROOTS):
            continue
        if any(mark in token for mark in ("<", ">", "...", "$", "=")):
            continue
        out.append(token)
    return out


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_links_resolve(doc):
    text = FENCE.sub("", doc.read_text(encoding="utf-8"))
    broken = []
    for target in LINK.findall(text):
        if re.match(r"[a-z]+:", target):
            continue
        file_part, _, anchor = target.partition("#")
        dest = (doc.parent / file_part).resolve() if file_part else doc
        if not dest.exists():
            broken.append(target)
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(target + " (no such heading)")
    assert not broken, f"{doc.relative_to(ROOT)}: broken links {broken}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_named_paths_exist(doc):
    text = doc.read_text(encoding="utf-8")
    missing = [alt for token in code_paths(text) for alt in expand(token) if not resolves(alt)]
    assert not missing, f"{doc.relative_to(ROOT)}: paths that do not exist {missing}"


def test_slug_matches_github():
    assert slug("CALVIN: the real simulator on a CPU") == "calvin-the-real-simulator-on-a-cpu"
    assert slug("Table III on the five medium tasks (6000 steps)") == "table-iii-on-the-five-medium-tasks-6000-steps"
    assert slug("`patch_xyz` masked mean against front") == "patch_xyz-masked-mean-against-front"
    assert expand("a/{b,c}_{d,e}") == ["a/b_d", "a/b_e", "a/c_d", "a/c_e"]
