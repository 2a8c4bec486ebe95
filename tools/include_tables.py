"""Refresh the tables that docs/results.md includes from docs/results/*.md.

    python tools/include_tables.py [docs/results.md]

Each block between `<!-- include: results/NAME.md -->` and `<!-- end include -->` is replaced by
that file as `dcmotion tables` last wrote it (headings two levels down).
"""

import sys
from pathlib import Path

from dcmotion.recipes.markdown import include_tables

if __name__ == "__main__":
    doc = Path(sys.argv[1] if len(sys.argv) > 1 else "docs/results.md")
    try:
        names = include_tables(doc)
    except (OSError, ValueError) as exc:
        sys.exit(f"include_tables: {exc}")
    print(f"{doc}: {len(names)} tables included ({', '.join(names) or 'no include blocks'})")
