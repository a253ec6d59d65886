"""The shipped text (code, comments, docs, configs) speaks of the project, not of how it was made.

Every tracked (or new, not ignored) text file is searched for words about the development process
(engineers, sessions, rounds of work, the tracker), for machine paths (``/work``, ``../shared``,
``/tmp/`` in docs) and for citations of a fact sheet that does not ship (``facts §N``). A hit fails
the test with ``file:line``. Cite the public source instead (the Allegro SDK, the XELA
documentation, the uSkin datasheets, the paper), and name the reference data folder as
``$TWIN_SHARED``.
"""
from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
THIS = Path(__file__).resolve().relative_to(REPO).as_posix()

# name -> (regex, case-insensitive); applied line by line
PATTERNS: dict[str, re.Pattern] = {k: re.compile(v, re.IGNORECASE) for k, v in {
    "tracker issue": r"\bissues?\b",
    # pytest's scope="session" and subprocess's start_new_session are not about the work
    "session": r"(?<![\w\"'])sessions?(?![\w\"'])",
    "engineer": r"\bengineers?\b",
    "integrator": r"\bintegrators?\b",
    "developer": r"\bdevelopers?\b",
    "numbered stop": r"\b(first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|eleventh|twelfth"
                     r"|thirteenth|fourteenth|fifteenth|\d+(st|nd|rd|th))\s+stops?\b|\bstops?\s+#?\d+\b"
                     r"|\b(this|that|next|previous|earlier|later) stop\b",
    "round of work": r"\brounds?\s+of\s+(work|changes|fixes|tuning)\b",
    "tried and reverted": r"\breverted\b|\bunmerged\b",
    "task of the work": r"\b(your|my) task\b|\bthe brief\b",
    "machine path /work": r"(?<![\w.-])/work(?![\w-])",
    "machine path ../shared": r"\.\./shared\b",
    "shared/ as a path": r"(?<![\w./-])shared/",
    "unshipped fact sheet": r"\bfacts\s*(§|\)|/)|\bfacts\.md\b|allegro_uskin\.md|§\s*\d",
}.items()}
# only in prose files: a temporary directory named in docs is this machine's layout
DOC_PATTERNS: dict[str, re.Pattern] = {"machine path /tmp/": re.compile(r"(?<![\w.-])/tmp/")}
DOC_SUFFIXES = {".md", ".rst", ".txt", ".toml"}

# (file, pattern name): hits that may stay, each with its reason
ALLOW: dict[tuple[str, str], str] = {
    # the test-time convention: a folder named shared beside the checkout (documented there)
    ("tests/conftest.py", "shared/ as a path"): "its error message names the folder it looked for",
}

SKIP_DIRS = {".git", "build", "dist", "runs", "trials", "data", "__pycache__", ".pytest_cache",
             ".hypothesis", ".benchmarks", ".venv"}
BINARY_SUFFIXES = {".png", ".jpg", ".jpeg", ".gif", ".mp4", ".pt", ".h5", ".npz", ".npy", ".obj", ".pdf"}


def product_files() -> list[str]:
    """Tracked files plus new, not ignored ones (git), else a walk of the tree."""
    try:
        out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                             cwd=REPO, capture_output=True, check=True, timeout=30).stdout
        files = sorted({f for f in out.decode().split("\0") if f})
    except (OSError, subprocess.SubprocessError):
        files = []
        for root, dirs, names in os.walk(REPO):
            dirs[:] = [d for d in dirs if d not in SKIP_DIRS and not d.endswith(".egg-info")]
            files += [(Path(root) / n).relative_to(REPO).as_posix() for n in names]
    return [f for f in files if f != THIS and Path(f).suffix.lower() not in BINARY_SUFFIXES
            and (REPO / f).is_file()]


def find_hits(files: list[str]) -> list[str]:
    hits = []
    for f in files:
        raw = (REPO / f).read_bytes()
        if b"\0" in raw[:8192]:
            continue
        pats = dict(PATTERNS)
        if Path(f).suffix.lower() in DOC_SUFFIXES:
            pats.update(DOC_PATTERNS)
        for n, line in enumerate(raw.decode("utf-8", errors="replace").splitlines(), 1):
            for name, rx in pats.items():
                m = rx.search(line)
                if m and (f, name) not in ALLOW:
                    hits.append(f"{f}:{n}: {name}: {m.group(0)!r} in {line.strip()[:100]!r}")
    return hits


def test_patterns_catch_what_they_are_for():
    bad = ["Found at the tenth stop.", "the previous engineer said", "see /work/shared/facts",
           "(facts §2)", "$TWIN_SHARED or ../shared", "The integrator commits.", "see issue #6",
           "the shared/real capture", "after this round of work", "Tried this stop and reverted"]
    for text in bad:
        assert any(rx.search(text) for rx in PATTERNS.values()), text
    good = ['@pytest.fixture(scope="session")', "start_new_session=True", "all zero stops streaming",
            "round(x, 3)", "the thumb's stop", "a shared machine", "twin/workers", "twin.backends.allegro_can"]
    for text in good:
        assert not any(rx.search(text) for rx in PATTERNS.values()), text


def test_product_text_names_no_process_and_no_machine_path():
    files = product_files()
    assert len(files) > 50 and "README.md" in files
    hits = find_hits(files)
    assert not hits, "process words or machine paths in the product:\n" + "\n".join(hits)
