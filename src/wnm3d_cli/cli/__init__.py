"""The `wnm3d` command: one small module per subcommand, each exposing ``register(app)``.

Commands parse flags, call the library and print; a :class:`~wnm3d_cli.errors.UserError` from the
library becomes a one-line ``error: ...`` on stderr and exit code 2.
"""

from __future__ import annotations

import importlib
import pkgutil
import signal
import sys

import typer

from ..errors import UserError

app = typer.Typer(
    name="wnm3d",
    help="Train and evaluate WNM-3D world navigation models on the embedded `homes` benchmark or at paper scale.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


@app.callback()
def _root() -> None:
    """Train and evaluate WNM-3D world navigation models on the embedded `homes` benchmark or at paper scale."""


for _info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
    if not _info.name.startswith("_"):
        importlib.import_module(f"{__name__}.{_info.name}").register(app)


class Interrupted(BaseException):
    """Ctrl-C (SIGINT) or SIGTERM, raised where the main thread is. Not a KeyboardInterrupt, which
    click would turn into "Aborted!", and not an Exception, which no ``except Exception`` swallows."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _interrupt(signum, frame) -> None:
    raise Interrupted(signum)


def main() -> None:
    """`wnm3d`: a UserError is one line and exit 2; an interruption stops the command (worker pools
    included) where it is, one line and exit 128 + the signal. Every step writes atomically, so what
    was finished is kept and the same command resumes from it."""
    previous = {sig: signal.signal(sig, _interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        app()
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except Interrupted as exc:
        name = signal.Signals(exc.signum).name
        print(f"error: interrupted ({name}); what was finished is kept: run the same command again to resume",
              file=sys.stderr)
        sys.exit(128 + exc.signum)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
