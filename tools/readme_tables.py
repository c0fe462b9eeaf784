"""Regenerates the README's result tables from the files under results/.

A generated table sits between two markers in README.md:

    <!-- coral-report: study results/paper cross_town -->
    ...the table, written by this tool...
    <!-- /coral-report -->

``study DIR NAME`` is table NAME (``per_stage``, ``cross_town``,
``factorial``, ``lidar``, ...) of ``coral study report DIR``; ``report ARGS
-- NAME`` the table of ``coral report ARGS``, ``probe report DIRS --
lidar_probe`` that of ``coral probe report DIRS`` (paths relative to the
repository root). Each block is the table file's Markdown without its
heading, so the README carries the numbers together with the notes that say
how they were computed.

    .venv/bin/python tools/readme_tables.py            # rewrite README.md
    .venv/bin/python tools/readme_tables.py --check    # exit 1 if it is stale

tests/test_readme_tables.py runs ``--check``, so a README that disagrees
with its results does not pass CI.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import re
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"(<!-- coral-report: (?P<spec>[^>]*?) -->\n)(?P<body>.*?)(<!-- /coral-report -->)", re.S)


def _spec(spec: str) -> tuple[tuple[str, ...], str]:
    """(the report command's arguments, the table's name) of a marker."""
    words = spec.split()
    if len(words) == 3 and words[0] == "study":
        return ("study", "report", words[1]), words[2]
    if len(words) >= 4 and words[0] == "report" and words[-2] == "--":
        return ("report", *words[1:-2]), words[-1]
    if len(words) >= 5 and words[:2] == ["probe", "report"] and words[-2] == "--":
        return ("probe", "report", *words[2:-2]), words[-1]
    raise ValueError(f"README marker {spec!r}: expected 'study DIR TABLE', 'report ARGS -- TABLE' or "
                     "'probe report DIRS -- TABLE'")


def _table(md: str) -> str:
    """A table file without its heading line."""
    lines = md.splitlines()
    if lines and lines[0].startswith("#"):
        lines = lines[1:]
    return "\n".join(lines).strip("\n") + "\n"


def render(readme: str) -> str:
    """README text with every generated block rewritten."""
    from coral.cli import main

    cache: dict[tuple[str, ...], Path] = {}
    with tempfile.TemporaryDirectory() as tmp:
        def table(spec: str) -> str:
            args, name = _spec(spec)
            if args not in cache:
                out = Path(tmp) / str(len(cache))
                cwd = os.getcwd()
                os.chdir(ROOT)  # the sources' paths in the notes stay relative
                try:
                    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
                        rc = main([*args, "--out", str(out)])
                finally:
                    os.chdir(cwd)
                if rc != 0:
                    raise RuntimeError(f"README marker {spec!r}: `coral {' '.join(args)}` failed ({rc})")
                cache[args] = out
            f = cache[args] / f"{name}.md"
            if not f.is_file():
                raise FileNotFoundError(f"README marker {spec!r}: the report wrote no {name}.md")
            # The report's own directory (merged reference rows) is a temporary one: name it stably.
            return _table(f.read_text(encoding="utf-8").replace(str(cache[args]), "REPORT"))

        return BLOCK.sub(lambda m: m.group(1) + table(m.group("spec")) + m.group(4), readme)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="exit 1 if README.md differs from what its results give")
    p.add_argument("--readme", default=str(ROOT / "README.md"))
    args = p.parse_args(argv)
    path = Path(args.readme)
    old = path.read_text(encoding="utf-8")
    new = render(old)
    if args.check:
        if new != old:
            print(f"{path}: generated tables are stale; run tools/readme_tables.py", file=sys.stderr)
            return 1
        return 0
    if new != old:
        tmp = path.with_suffix(".md.tmp")
        tmp.write_text(new, encoding="utf-8")
        os.replace(tmp, path)
    n = len(BLOCK.findall(old))
    print(f"{path}: {n} generated table(s){' rewritten' if new != old else ', unchanged'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
