"""The README and docs/: every relative link resolves (files and #headings) and every `navcmpo ...` command
line parses with the CLI's own parser (tests/markdown.py says what is read); a bad sample fails both."""

from pathlib import Path

import pytest

from tests.markdown import command_errors, count_commands, link_errors

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def test_the_docs_pages_exist_and_the_readme_links_every_one():
    names = {p.name for p in PAGES}
    assert {"data.md", "training.md", "evaluation.md", "serving.md", "scenes.md", "results.md", "design.md"} <= names
    readme = (ROOT / "README.md").read_text()
    missing = [p.name for p in PAGES[1:] if f"(docs/{p.name})" not in readme]
    assert not missing, f"README.md does not link {missing}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_relative_link_resolves(page):
    assert link_errors(page) == []


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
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
