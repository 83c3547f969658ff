"""The command line shared by the generated scene assets (PSM, Baxter, hand URDFs; kidney mesh).

Each asset module's ``main`` calls :func:`run_asset_writer` with its output paths and
writer; the command writes the files and prints one JSON line naming them.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class AssetOutput:
    """One output path argument of an asset writer.

    Attributes:
        name: the positional argument's name (upper case, e.g. ``"OUTPUT"``).
        help: what the file is.
        default: the path written when the argument is left out; ``None`` makes it required.
    """

    name: str
    help: str
    default: Path | None = None


def run_asset_writer(
    argv: Sequence[str] | None,
    *,
    prog: str,
    description: str,
    outputs: Sequence[AssetOutput],
    write: Callable[..., Mapping[str, Path]],
) -> int:
    """Parses the output paths, calls ``write(*paths)`` and prints its result as one JSON line.

    Args:
        argv: the arguments after the program name (``None``: ``sys.argv[1:]``).
        prog: the program name shown in the usage line.
        description: the ``--help`` description.
        outputs: the positional output paths, in the order ``write`` takes them.
        write: writes the asset; returns a label -> written path mapping (printed).

    Returns:
        The exit status: 0 once written (argparse exits 0 on ``--help``, 2 on bad arguments).
    """
    parser = argparse.ArgumentParser(prog=prog, description=description)
    for output in outputs:
        if output.default is None:
            parser.add_argument(output.name.lower(), metavar=output.name, help=output.help)
        else:
            parser.add_argument(output.name.lower(), metavar=output.name, nargs="?",
                                default=output.default,
                                help=f"{output.help} (default: {output.default})")
    args = parser.parse_args(argv)
    paths = [Path(os.fspath(getattr(args, output.name.lower()))) for output in outputs]
    written = write(*paths)
    sys.stdout.write(json.dumps({label: str(path) for label, path in written.items()}) + "\n")
    return 0
