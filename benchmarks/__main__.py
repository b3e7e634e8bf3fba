"""The index of the benchmark scripts: each one's name and the first paragraph of its docstring (what it measures).

    python -m benchmarks
"""

from __future__ import annotations

import ast
from pathlib import Path

NOT_SCRIPTS = {"__init__", "__main__", "common"}


def scripts() -> dict[str, str]:
    """Script name -> the first paragraph of its module docstring on one line, read from the source (nothing is
    imported)."""
    found = {}
    for path in sorted(Path(__file__).resolve().parent.glob("*.py")):
        if path.stem not in NOT_SCRIPTS:
            docstring = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))) or ""
            found[path.stem] = " ".join(docstring.split("\n\n")[0].split()) or "(no docstring)"
    return found


def main() -> None:
    listed = scripts()
    width = max(map(len, listed))
    print("Benchmarks (python -m benchmarks.NAME --help for each one's options):\n")
    for name, line in listed.items():
        print(f"  {name:<{width}}  {line}")


if __name__ == "__main__":
    main()
