"""Write constraints.txt: the exact versions of every package dcmotion[demo,prepare,test] installs.

The versions are those of the environment this runs in (the one the test suite passed in):
dcmotion's declared requirements, every extra's, and what each of them requires in turn.
`make` and `.ci/run` install with `pip install -c constraints.txt ...`. Regenerate with

    .venv/bin/python tools/make_constraints.py
"""

from __future__ import annotations

import argparse
import re
import tomllib
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement

REPO = Path(__file__).resolve().parents[1]
#: the torch build is a local version (2.13.0+cpu); the constraint names the release
STRIP_LOCAL = {"torch"}


def _canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def closure(requirements: list[str]) -> dict[str, str]:
    """canonical name -> installed version of the requirements and everything they require
    (markers evaluated for this interpreter, the extras asked for included)."""
    found: dict[str, str] = {}
    todo = [(Requirement(r), ()) for r in requirements]
    while todo:
        req, extras = todo.pop()
        env = {"extra": extras[0]} if extras else {"extra": ""}
        if req.marker is not None and not req.marker.evaluate(env):
            continue
        name = _canonical(req.name)
        try:
            dist = metadata.distribution(req.name)
        except metadata.PackageNotFoundError:
            raise SystemExit(
                f"{req.name} is required but not installed in this environment"
            ) from None
        if name in found and not req.extras:
            continue
        found[name] = dist.version
        for sub in dist.requires or []:
            sub_req = Requirement(sub)
            if sub_req.marker is None:
                todo.append((sub_req, ()))
            else:
                for extra in ("", *req.extras):
                    if sub_req.marker.evaluate({"extra": extra}):
                        todo.append((sub_req, ()))
                        break
    return found


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "constraints.txt")
    args = parser.parse_args()
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    requirements = list(project["dependencies"])
    for extra in project.get("optional-dependencies", {}).values():
        requirements += extra
    pins = closure(requirements)
    lines = [
        "# The exact set dcmotion's tests pass with (tools/make_constraints.py writes this file).",
        "# pip install -c constraints.txt -e '.[demo,prepare,test]'",
    ]
    for name in sorted(pins):
        version = pins[name].split("+")[0] if name in STRIP_LOCAL else pins[name]
        lines.append(f"{name}=={version}")
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    tmp.replace(args.out)
    print(f"{args.out}: {len(pins)} packages")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
