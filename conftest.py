"""Repository-level pytest settings (the test suite's own fixtures are in tests/conftest.py).

The BenchMARL integration's doctests need BenchMARL, which only the low-end venv has
(BenchMARL 1.5.2 needs torchrl < 0.12): elsewhere they are not collected.
"""

from __future__ import annotations

import importlib.util

collect_ignore_glob = (
    ["ace_torchrl/integrations/benchmarl/*"]
    if importlib.util.find_spec("benchmarl") is None
    else []
)
