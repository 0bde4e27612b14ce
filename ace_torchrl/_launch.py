"""The ``ace-torchrl`` command's entry point: light, so that a Ctrl-C while the real CLI is
imported (torch, torchrl and the simulators: seconds) is one line and exit 130, as it is
anywhere else before a run trains, instead of a traceback."""

from __future__ import annotations

import signal
import sys
from collections.abc import Sequence

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """``ace_torchrl.experiments.cli.main``, imported here."""
    try:
        from ace_torchrl.experiments.cli import main as cli_main
    except KeyboardInterrupt:
        print(
            "ace-torchrl: interrupted while starting, before anything was done; run the same "
            "command again",
            file=sys.stderr,
        )
        return 128 + signal.SIGINT
    return cli_main(argv)


if __name__ == "__main__":
    sys.exit(main())
