"""The README's split into docs/ pages moved text and cut none: every number-bearing word of the README of REV
(default 3583ede, the last commit before the split) is found, at least as often, in README.md + docs/*.md today, and
the sentences of that README that are not found word for word are listed for a reader to check (link and heading
edits). A one-off check for the reviewer, not a test: a figure replaced by a new measurement is a change it reports.

    python tests/check_readme_split.py [REV]

Words: whitespace-split, outer punctuation stripped, a leading docs/ dropped (images moved beside the pages)."""
import collections
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def numbers(text: str) -> collections.Counter:
    out = collections.Counter()
    for w in text.split():
        w = w.strip("()[]{},.;:*_|`'\"!?")
        if re.search(r"\d", w):
            out[w.replace("](docs/", "](").removeprefix("docs/")] += 1
    return out


def main(rev: str) -> int:
    old = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:README.md"], capture_output=True, text=True,
                         check=True).stdout
    new = (ROOT / "README.md").read_text() + "\n".join(p.read_text() for p in sorted((ROOT / "docs").glob("*.md")))
    was, now = numbers(old), numbers(new)
    absent = sorted(t for t in was if now[t] == 0)
    fewer = sorted(t for t in was if 0 < now[t] < was[t])
    print(f"README of {rev}: {sum(was.values())} number-bearing words ({len(was)} distinct); "
          f"absent now: {len(absent)}, fewer now: {len(fewer)}")
    for t in absent:
        print(f"  absent: {t!r} ({was[t]}x before)")
    for t in fewer:
        print(f"  fewer:  {t!r} ({was[t]}x before, {now[t]}x now)")
    norm = lambda s: re.sub(r"\s+", " ", s.replace("](docs/", "](")).strip()  # noqa: E731
    flat = norm(new)
    pieces = [p for p in re.split(r"(?<=[.:;])\s+|\n\n|\n(?=[|#`-])", old) if len(p.strip()) > 3]
    edited = [p for p in pieces if norm(p) not in flat]
    print(f"{len(pieces)} sentences and table rows; {len(edited)} not found word for word (edited in the move):")
    for p in edited:
        print(f"  {norm(p)[:160]}")
    return 1 if absent or fewer else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "3583ede"))
