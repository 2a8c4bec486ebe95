"""What a wheel install carries: every bundled asset matches a package-data pattern."""

import fnmatch
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _matches(rel: str, pattern: str) -> bool:
    # setuptools globs: "**/" spans zero or more folders
    if fnmatch.fnmatch(rel, pattern) or fnmatch.fnmatch(rel, pattern.replace("/**/", "/")):
        return True
    return pattern.startswith("**/") and fnmatch.fnmatch(rel.rsplit("/", 1)[-1], pattern[3:])


def test_every_bundled_asset_ships_in_the_wheel():
    data = tomllib.loads((REPO / "pyproject.toml").read_text())
    patterns = data["tool"]["setuptools"]["package-data"]["dcmotion"]
    package = REPO / "src" / "dcmotion"
    assets = [p for p in (package / "assets").rglob("*") if p.is_file()]
    assert {p.relative_to(package / "assets").parts[0] for p in assets} >= {"model", "evaluator"}
    missing = [str(p.relative_to(package)) for p in assets
               if not any(_matches(str(p.relative_to(package)), pat) for pat in patterns)]  # fmt: skip
    assert not missing, f"not in [tool.setuptools.package-data]: {missing}"
