"""The README, the docs/*.md pages and FORMATS.md link to what exists: every relative link points at a file of the
repository (a `#section` at a heading of the page it names), and every image is a file that opens as an image.
Fenced code and inline code are not links; http(s) and mailto links are not checked (no network here)."""
import re
import warnings
from pathlib import Path

import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "FORMATS.md"]  # FORMATS.md links them too
# pages written on another branch, which the README links already: absent here is allowed (said in a warning),
# present they are checked like every other target
PENDING: set[str] = set()
LINK = re.compile(r"(!?)\[((?:[^\[\]]|\[[^\[\]]*\])*)\]\(\s*<?([^()\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")


def unfenced(text: str) -> str:
    """The page without its fenced blocks."""
    return re.sub(r"^(```|~~~).*?^\1\s*$", "", text, flags=re.S | re.M)


def prose(text: str) -> str:
    """The page without its fenced blocks and inline code (neither holds links)."""
    return re.sub(r"`[^`\n]*`", "", unfenced(text))


def links(page: Path) -> list[tuple[bool, str]]:
    """(is an image, target) of every inline Markdown link and image of a page."""
    return [(bang == "!", target) for bang, _, target in LINK.findall(prose(page.read_text()))]


def anchors(page: Path) -> set[str]:
    """The #section ids GitHub gives the headings of a page: lower case, punctuation but - and _ dropped, spaces to -,
    a repeated heading suffixed -1, -2, ..."""
    seen: dict[str, int] = {}
    out = set()
    for line in unfenced(page.read_text()).splitlines():
        m = re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
        if not m:
            continue
        title = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", m.group(1))  # a link in a heading: its text
        slug = re.sub(r"[^\w\- ]", "", title.lower().replace("`", "")).replace(" ", "-")
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def test_the_pages_exist_and_have_links():
    names = {str(p.relative_to(ROOT)) for p in PAGES}
    assert "README.md" in names and len(names) >= 9, names  # the README, its seven docs pages at least, FORMATS.md
    assert all(links(p) for p in PAGES), [str(p.relative_to(ROOT)) for p in PAGES if not links(p)]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_points_at_a_file_and_every_image_shows(page):
    bad, pending = [], []
    for image, target in links(page):
        if re.match(r"[a-z][a-z0-9+.-]*:", target):  # https:, mailto:
            continue
        path_part, _, anchor = target.partition("#")
        path = (page.parent / path_part).resolve() if path_part else page
        rel = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
        if not path.is_relative_to(ROOT):
            bad.append(f"{target}: outside the repository")
        elif not path.exists():
            (pending if str(rel) in PENDING else bad).append(f"{target}: {rel} does not exist")
        elif image:
            try:
                with Image.open(path) as im:
                    im.verify()  # a broken or truncated file raises
            except Exception as e:  # noqa: BLE001 (any reason it does not open is the failure)
                bad.append(f"{target}: not an image ({type(e).__name__}: {e})")
        elif anchor and path.suffix == ".md" and anchor not in anchors(path):
            bad.append(f"{target}: no heading #{anchor} in {rel}")
    if pending:
        warnings.warn(f"{page.name}: links to pages written elsewhere, absent here: {pending}")
    assert not bad, f"{page.relative_to(ROOT)}: broken links:\n" + "\n".join(bad)


def test_the_link_check_sees_what_it_should(tmp_path):
    """The checker itself: a link in code is no link, a wrong anchor and a non-image are caught."""
    (tmp_path / "a.md").write_text("# A page\n## Two `words`, here\n[x](b.md#two-words-here) `[y](nope.md)`\n"
                                   "```bash\n[z](nope.md)\n```\n![i](b.md)\n")
    (tmp_path / "b.md").write_text("## Two `words`, here\n")
    assert links(tmp_path / "a.md") == [(False, "b.md#two-words-here"), (True, "b.md")]
    assert anchors(tmp_path / "b.md") == {"two-words-here"}
    with pytest.raises(Exception):
        Image.open(tmp_path / "b.md")
