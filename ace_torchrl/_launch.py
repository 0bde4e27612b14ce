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
        super().__init__(signum)  # (args: what unpickling calls it with)
        self.signum = int(signum)

    def __str__(self) -> str:
        return signal_name(self.signum)


def signal_name(signum: int) -> str:
    """``SIGTERM`` for 15; a real-time signal, which has no name, as ``signal N``."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def named(err: KeyboardInterrupt) -> str:
    """`` (SIGTERM)`` for a signal other than Ctrl-C's, to follow ``interrupted``."""
    signum = signum_of(err)
    return "" if signum == signal.SIGINT else f" ({signal_name(signum)})"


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
        print(
            f"ace-torchrl: interrupted{named(err)} while starting, before anything was done; run the "
            "same command again",
            file=sys.stderr,
        )
        return 128 + signum_of(err)
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)
    return cli_main(argv)


if __name__ == "__main__":
    sys.exit(main())
