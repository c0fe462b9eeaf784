"""The README's generated result tables agree with the files under results/
(tools/readme_tables.py)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _tool():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("readme_tables", ROOT / "tools" / "readme_tables.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_readme_tables_are_those_the_results_give() -> None:
    tool = _tool()
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(tool.BLOCK.findall(text)) >= 2
    assert tool.render(text) == text, "README.md is stale: run .venv/bin/python tools/readme_tables.py"


def test_a_changed_number_is_found_and_a_bad_marker_named(tmp_path: Path) -> None:
    tool = _tool()
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    m = tool.BLOCK.search(text)
    assert m is not None
    one = m.group(0) + "\n"  # a README of the first block alone
    body = m.group("body")
    readme = tmp_path / "README.md"
    readme.write_text(one.replace(body, body.replace("|", "| 1", 1), 1), encoding="utf-8")
    assert tool.main(["--check", "--readme", str(readme)]) == 1
    assert tool.main(["--readme", str(readme)]) == 0 and readme.read_text(encoding="utf-8") == one
    with pytest.raises(ValueError, match="README marker 'studies x': expected"):
        tool.render("<!-- coral-report: studies x -->\n<!-- /coral-report -->")
