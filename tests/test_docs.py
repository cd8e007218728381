"""The docs describe the product as it is: no diary of how it got there.

Scans the READMEs, docs/, the results files, the model cards and every Python comment for
the patterns in tests/data/history_words.txt (words that narrate the work rather than
describe the product).
"""

from __future__ import annotations

import io
import re
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
HISTORY = re.compile(
    "|".join(p for p in (ROOT / "tests" / "data" / "history_words.txt").read_text().splitlines() if p),
    re.IGNORECASE,
)
DOCS = [
    "README.md",
    "docs/*.md",
    "training/README.md",
    "training/results/*.md",
    "benchmarks/results/**/*.md",
    "model/artifacts/**/*.md",
]
CODE = ["model", "training", "service", "clients", "benchmarks", "tests", "examples"]


def doc_files() -> list[Path]:
    return sorted({p for pattern in DOCS for p in ROOT.glob(pattern)})


def comments(path: Path) -> list[tuple[int, str]]:
    out = []
    for tok in tokenize.generate_tokens(io.StringIO(path.read_text()).readline):
        if tok.type == tokenize.COMMENT:
            out.append((tok.start[0], tok.string))
    return out


def test_docs_tell_no_history():
    found = [
        f"{p.relative_to(ROOT)}:{n}: {m.group(0)!r}"
        for p in doc_files()
        for n, line in enumerate(p.read_text().splitlines(), 1)
        if (m := HISTORY.search(line))
    ]
    assert not found, "history in the docs:\n" + "\n".join(found)


def test_code_comments_tell_no_history():
    found = []
    for folder in CODE:
        for path in sorted((ROOT / folder).rglob("*.py")):
            if "gen" in path.parts or "_proto" in path.parts or path.name == "test_docs.py":
                continue
            found += [
                f"{path.relative_to(ROOT)}:{n}: {text.strip()}" for n, text in comments(path) if HISTORY.search(text)
            ]
    assert not found, "history in code comments:\n" + "\n".join(found)


def test_readme_is_a_front_door():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 150


LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def test_relative_links_in_the_docs_resolve():
    broken = [
        f"{p.relative_to(ROOT)}: {target}"
        for p in doc_files()
        for target in LINK.findall(p.read_text())
        if "://" not in target and not target.startswith("mailto:") and not (p.parent / target).exists()
    ]
    assert not broken, "links to nothing:\n" + "\n".join(broken)


def test_every_benchmark_result_names_its_cpu_and_date():
    """Results live in one folder per CPU family, and each file says which CPU and when."""
    results = ROOT / "benchmarks" / "results"
    files = sorted(results.glob("*/*.md"))
    assert files, "no results files"
    date = re.compile(r"\b20\d\d-\d\d-\d\d\b")
    cpu = re.compile(r"EPYC|Xeon|Ryzen|Core|AMD|Intel")
    missing = [
        str(f.relative_to(ROOT))
        for f in files
        if not (date.search(f.read_text()[:1500]) and cpu.search(f.read_text()[:1500]))
    ]
    assert not missing, "results files without their CPU and date near the top:\n" + "\n".join(missing)
    assert not list(results.glob("*.json")), "results belong in a CPU family's folder"
