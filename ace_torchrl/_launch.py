"""The ``ace-torchrl`` command's entry point: light, so that a Ctrl-C while the real CLI is
imported (torch, torchrl and the simulators: seconds) is one line and exit 130, as it is
anywhere else before a run trains, instead of a traceback; SIGTERM there is the same line
and exit 143."""

from __future__ import annotations

import signal
import sys
from collections.abc import Sequence

__all__ = ["main"]


class Terminated(KeyboardInterrupt):
    """SIGTERM where no run or sweep handles it (they replace the handler while they run):
    handled as Ctrl-C is there, with exit status 128 + ``signum``, not a silent kill."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = int(signum)


def raise_terminated(signum: int, frame: object) -> None:
    """A SIGTERM handler that raises :class:`Terminated`."""
    raise Terminated(signum)


def signum_of(err: KeyboardInterrupt) -> int:
    """The signal behind ``err``: SIGINT for Ctrl-C, else the one it carries."""
    return getattr(err, "signum", signal.SIGINT)


def main(argv: Sequence[str] | None = None) -> int:
    """``ace_torchrl.experiments.cli.main``, imported here (SIGTERM handled meanwhile)."""
    previous = signal.signal(signal.SIGTERM, raise_terminated)
    try:
        from ace_torchrl.experiments.cli import main as cli_main
    except KeyboardInterrupt as err:
        name = (
            "" if signum_of(err) == signal.SIGINT else f" ({signal.Signals(signum_of(err)).name})"
        )
        print(
            f"ace-torchrl: interrupted{name} while starting, before anything was done; run the "
            "same command again",
            file=sys.stderr,
        )
        return 128 + signum_of(err)
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)
    return cli_main(argv)


if __name__ == "__main__":
    sys.exit(main())
