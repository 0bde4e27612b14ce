"""Write the exact package set an environment resolved to, as a pip constraints file.

`make lock` runs it in `.venv` (-> constraints/high.txt) and `.venv-low`
(-> constraints/low.txt). Only the dependency closure of ace-torchrl and the extras that
environment installed is written (not whatever else happens to be in the venv), so the file
is what `pip install -c FILE -e ".[extras]"` needs to reproduce it exactly.

Pins are public versions: a local label (torch's ``+cpu``) is dropped, since PyPI serves no
local versions, while ``torch==2.13.0`` still matches ``2.13.0+cpu`` (PEP 440) and pip prefers
that build wherever a find-links directory or index offers it.

Usage: python .ci/lock.py EXTRA[,EXTRA...] > constraints/FILE.txt
"""

from __future__ import annotations

import importlib.metadata as md
import re
import sys

from packaging.requirements import Requirement
from packaging.version import Version


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def closure(root: str, extras: set[str]) -> dict[str, str]:
    """Installed name -> version for ``root[extras]`` and everything it needs, recursively."""
    dists = {_norm(d.metadata["Name"]): d for d in md.distributions()}
    seen: dict[str, str] = {}
    todo: list[tuple[str, set[str]]] = [(_norm(root), extras)]
    while todo:
        name, wanted = todo.pop()
        dist = dists.get(name)
        if dist is None:
            continue  # an optional marker-excluded or uninstalled requirement
        first = name not in seen
        seen[name] = dist.version
        for line in dist.requires or []:
            req = Requirement(line)
            envs = [{"extra": e} for e in wanted] or [{"extra": ""}]
            if req.marker is not None and not any(req.marker.evaluate(e) for e in envs):
                continue
            if req.marker is None and not first:
                continue  # already expanded this distribution's unconditional requirements
            todo.append((_norm(req.name), set(req.extras)))
    seen.pop(_norm(root), None)
    return seen


def public(version: str) -> str:
    """``version`` without its local label: ``"2.13.0+cpu"`` -> ``"2.13.0"``."""
    return Version(version).public if "+" in version else version


def main() -> None:
    extras = set(filter(None, sys.argv[1].split(","))) if len(sys.argv) > 1 else set()
    pins = closure("ace-torchrl", extras)
    pins["pip"] = md.version("pip")  # the installer itself, upgraded first by the Makefile
    print(f"# Written by `python .ci/lock.py {','.join(sorted(extras))}`; edit with `make lock`.")
    print(f"# Python {sys.version.split()[0]}")
    for name in sorted(pins):
        print(f"{name}=={public(pins[name])}")


if __name__ == "__main__":
    main()
