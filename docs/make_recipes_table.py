"""Write the table of every recipe in docs/recipes.md from the model registry.

Every model that :mod:`recipes` registers is one row: its name, where it comes from (the
registration's ``paper_ref``) and its description. The table lies between the two markers
below in docs/recipes.md; tests/test_docs.py checks that it is current.

Usage::

    python docs/make_recipes_table.py           # rewrite the table
    python docs/make_recipes_table.py --check   # exit 1 when it is not current
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "recipes.md"
BEGIN = "<!-- the table of every recipe: written by docs/make_recipes_table.py -->"
END = "<!-- end of the table of every recipe -->"


def recipes_table() -> str:
    """The markdown table of every registered recipe, sorted by name."""
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    import recipes  # noqa: F401  (registers the recipes)
    from lidarreg.models.registry import list_models, model_entry

    rows = ["| name | paper | what it is |", "|---|---|---|"]
    for name in list_models():
        entry = model_entry(name)
        if entry.module.split(".")[0] != "recipes":
            continue
        rows.append(f"| `{name}` | {entry.paper_ref} | {entry.description} |")
    return "\n".join(rows) + "\n"


def with_table(text: str, table: str) -> str:
    """``text`` (the page) with the table between the markers replaced."""
    if BEGIN not in text or END not in text:
        raise ValueError(f"{PAGE.name} lacks the markers of the table ({BEGIN} ... {END})")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{BEGIN}\n{table}{END}{tail}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only check that the table is current")
    args = parser.parse_args(argv)
    text = PAGE.read_text()
    new = with_table(text, recipes_table())
    if args.check:
        if new != text:
            print(f"{PAGE.relative_to(ROOT)} is not current: run python docs/make_recipes_table.py")
            return 1
        return 0
    PAGE.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
