"""Print the requirements of this project's extras, one a line, for the images' dependency layer.

Why: installing ``".[server,triton]"`` from the copied sources makes every edit to a source file
or README.md reinstall every dependency (a minute or more per image). The images install these
requirements first, from pyproject.toml and the constraints alone, in a layer that only changes
when they do; then the package itself. Self-references (``causal-spectral-policy[data]``) are
followed.

    python docker/deps.py pyproject.toml server,triton
"""

from __future__ import annotations

import re
import sys

import tomllib


def requirements(pyproject: str, extras: list[str]) -> list[str]:
    with open(pyproject, "rb") as f:
        project = tomllib.load(f)["project"]
    optional = project.get("optional-dependencies", {})
    self_ref = re.compile(rf"^{re.escape(project['name'])}\s*\[([^\]]+)\]\s*$")
    out = list(project.get("dependencies", []))
    todo, seen = list(extras), set()
    while todo:
        extra = todo.pop(0)
        if extra in seen:
            continue
        seen.add(extra)
        if extra not in optional:
            raise SystemExit(f"error: no extra {extra!r} in {pyproject}")
        for req in optional[extra]:
            m = self_ref.match(req)
            if m:
                todo += [e.strip() for e in m.group(1).split(",")]
            else:
                out.append(req)
    return list(dict.fromkeys(out))


if __name__ == "__main__":
    print("\n".join(requirements(sys.argv[1], sys.argv[2].split(","))))
