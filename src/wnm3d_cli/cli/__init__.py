"""The `wnm3d` command: one small module per subcommand, each exposing ``register(app)``.

Commands parse flags, call the library and print; a :class:`~wnm3d_cli.errors.UserError` from the
library becomes a one-line ``error: ...`` on stderr and exit code 2.
"""

from __future__ import annotations

import importlib
import pkgutil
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


def main() -> None:
    try:
        app()
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
