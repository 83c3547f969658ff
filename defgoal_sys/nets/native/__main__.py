"""``python -m defgoal_sys.nets.native``: builds the compiled PointConv kernels (every ISA variant) into the cache."""

from __future__ import annotations

import argparse
import logging
import sys

from defgoal_sys.nets.native import NativeKernelError, build


def main(argv: list[str] | None = None) -> int:
    """Builds the kernels; prints one library path a line. Exit 1 (with the reason) if it fails."""
    parser = argparse.ArgumentParser(prog="python -m defgoal_sys.nets.native", description=__doc__)
    parser.add_argument("--force", action="store_true", help="rebuild even if the cached library exists")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        paths = build(force=args.force)
    except NativeKernelError as error:
        logging.getLogger(__name__).error("%s", error)
        return 1
    sys.stdout.write("".join(f"{path}\n" for path in paths))
    return 0


if __name__ == "__main__":
    sys.exit(main())
