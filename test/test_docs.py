"""The documentation says what the code does: every parameter with its default, every link
resolving, a README a newcomer reads through."""

from __future__ import annotations

import re

import pytest
from support import REPO_ROOT

from gx2_driver.node import PARAMETERS as GX2_PARAMETERS
from inalign_nodes import params

DOCS = REPO_ROOT / "docs"


def _cell(value: object) -> str:
    """A default as docs/parameters.md writes it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f"`{value}`" if value else "`''`"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_cell(v) for v in value) + "]"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def _rows() -> dict[str, str]:
    """Parameter name -> the default cell of its row in docs/parameters.md."""
    rows = {}
    for line in (DOCS / "parameters.md").read_text().splitlines():
        found = re.match(r"\| `([a-z_]+)` \| ([^|]*) \|", line)
        if found:
            rows[found.group(1)] = found.group(2).strip()
    return rows


def test_every_parameter_of_every_node_is_documented_with_its_default() -> None:
    rows = _rows()
    specs = [*params.ALIGNMENT_PARAMS, *params.STRAPDOWN_PARAMS, *GX2_PARAMETERS]
    missing = sorted({s.name for s in specs} - set(rows))
    assert not missing, f"docs/parameters.md lacks {missing}"
    wrong = {
        s.name: (rows[s.name], _cell(s.default)) for s in specs if rows[s.name] != _cell(s.default)
    }
    assert not wrong, wrong
    assert not set(rows) - {s.name for s in specs}, "docs/parameters.md lists what no node has"


@pytest.mark.parametrize(
    "doc", ["README.md", *(f"docs/{p.name}" for p in sorted(DOCS.glob("*.md")))]
)
def test_every_local_link_resolves(doc: str) -> None:
    path = REPO_ROOT / doc
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", path.read_text()):
        if "://" in target:
            continue
        assert (path.parent / target).exists(), f"{doc} links to {target}, which is not there"


def test_the_readme_stays_short() -> None:
    assert len((REPO_ROOT / "README.md").read_text()) < 10_000
