"""``python -m jaxdem.io.config [--write PATH]``: the configuration reference (Markdown), generated
from the schema; on stdout, or written to ``PATH`` (``docs/configuration.md``)."""

import argparse
import sys
from pathlib import Path

from .reference import reference_markdown


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m jaxdem.io.config",
                                description="Print (or write) the configuration reference, generated from the schema.")
    p.add_argument("--write", metavar="PATH", help="write the page to PATH (docs/configuration.md) instead of stdout")
    args = p.parse_args(argv)
    text = reference_markdown()
    if args.write:
        Path(args.write).write_text(text, encoding="utf-8")
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
