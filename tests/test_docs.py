"""The documentation's Python snippets run, page by page, as written (README.md, docs/**/*.md).

A ```` ```python ```` block is executed; the blocks of one page share a namespace, in order,
as a reader would paste them. A ```` ```py ```` block is illustrative (a fragment of a larger
script, or a long run) and is not. A page whose first line is ``<!-- requires: X -->`` runs
only where ``X`` imports (the BenchMARL page: in the low-end venv).
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]
BLOCK = re.compile(r"^```python\n(.*?)^```", re.M | re.S)


def _blocks(page: Path) -> list[str]:
    return BLOCK.findall(page.read_text())


def test_pages_exist_and_the_components_have_snippets():
    names = {p.relative_to(DOCS).as_posix() for p in PAGES if p.is_relative_to(DOCS)}
    for page in (
        "index.md",
        "components/screening.md",
        "components/adaptive_weighting.md",
        "components/envs.md",
        "components/change_hook.md",
        "components/metrics.md",
        "benchmarl.md",
    ):
        assert page in names and _blocks(DOCS / page), page


@pytest.mark.parametrize("page", [p for p in PAGES if _blocks(p)], ids=lambda p: p.stem)
def test_snippets_run(page, tmp_path, monkeypatch):
    first = page.read_text().splitlines()[0]
    need = re.match(r"<!-- requires: (\w+) -->", first)
    if need and importlib.util.find_spec(need.group(1)) is None:
        pytest.skip(f"{page.name} needs {need.group(1)}")
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": f"docs_{page.stem}"}
    for i, code in enumerate(_blocks(page)):
        exec(compile(code, f"{page.name}[block {i}]", "exec"), namespace)


def test_every_public_class_has_a_runnable_example():
    """docs/api.md's promise: every class the public subpackages export (exceptions aside)
    has a doctest (which ``--doctest-modules`` runs)."""
    import importlib
    import inspect

    missing = []
    for sub in ("data", "envs", "modules", "objectives", "trainers", "metrics", "experiments"):
        module = importlib.import_module(f"ace_torchrl.{sub}")
        for name in module.__all__:
            obj = getattr(module, name)
            documented = ">>>" in (getattr(obj, "__doc__", None) or "")
            if inspect.isclass(obj) and not issubclass(obj, BaseException) and not documented:
                missing.append(f"ace_torchrl.{sub}.{name}")
    report = importlib.import_module("ace_torchrl.experiments.report")
    missing += [
        f"ace_torchrl.experiments.report.{n}"
        for n in report.__all__
        if inspect.isclass(getattr(report, n)) and ">>>" not in (getattr(report, n).__doc__ or "")
    ]
    assert not missing
