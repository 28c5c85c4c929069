"""The README and docs/: every page is in the site's nav, the generated references match the code, every relative
link resolves (files and #headings) and every `navcmpo ...` command line parses with the CLI's own parser
(tests/markdown.py says what is read); a bad sample fails both."""

from pathlib import Path

import pytest

from tests.markdown import command_errors, count_commands, link_errors

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]
ID = lambda p: str(p.relative_to(ROOT))  # noqa: E731


def _nav_files(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    if isinstance(node, dict):
        return [f for v in node.values() for f in _nav_files(v)]
    return [f for v in node for f in _nav_files(v)]


def test_every_page_is_in_the_site_and_the_readme_opens_every_journey():
    import yaml

    site = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    nav = _nav_files(site["nav"])
    assert sorted(nav) == sorted(str(p.relative_to(DOCS)) for p in PAGES[1:]), "mkdocs.yml nav and docs/ differ"
    readme = (ROOT / "README.md").read_text()
    for page in ("index.md", "tutorials/quickstart.md", "tutorials/your-building.md", "tutorials/serve.md",
                 "tutorials/reproduce.md", "results.md"):
        assert f"(docs/{page})" in readme, f"README.md does not link docs/{page}"


def test_the_generated_reference_pages_match_the_code():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, str(DOCS / "gen_reference.py"), "--check"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr


@pytest.mark.parametrize("page", PAGES, ids=ID)
def test_every_relative_link_resolves(page):
    assert link_errors(page) == []


@pytest.mark.parametrize("page", PAGES, ids=ID)
def test_every_navcmpo_command_parses(page):
    assert command_errors(page.read_text()) == []


def test_the_pages_hold_commands_to_check():
    assert sum(count_commands(p.read_text()) for p in PAGES) >= 40


BAD = """# A page

## Set up

[fine](#set-up) [dead file](no-such-page.md) [dead heading](#no-such-heading) [site](https://example.org)
`navcmpo eval --polcy CKPT` and `navcmpo trian stage1 --data X` and `navcmpo data build [--workers W]`

```bash
navcmpo eval --policy expert --episodes 2 --out runs/e.h5 && navcmpo eval --polcy expert --out x.h5
OMP_NUM_THREADS=1 nice -n 19 navcmpo data label runs/ep.zarr \\
    --augment many   # not a number
navcmpo trian stage1 --data x
```

```
navcmpo output lines are not read --at-all
```
"""


def test_a_misspelled_option_a_dead_link_and_an_unknown_command_fail(tmp_path):
    page = tmp_path / "bad.md"
    page.write_text(BAD)
    links = link_errors(page)
    assert len(links) == 2 and "no-such-page.md" in links[0] and "#no-such-heading" in links[1]
    errors = command_errors(BAD)
    assert len(errors) == 5, errors
    assert "--polcy" in errors[0] and "--augment" in errors[1] and "trian" in errors[2]
    assert "has no option --polcy" in errors[3] and "has no subcommand 'trian'" in errors[4]
    assert count_commands(BAD) == 4
