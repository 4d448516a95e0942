"""The ``solidray`` command line.

Each subcommand lives in the module that does its work, as a pair of functions
``add_arguments(parser)`` and ``run(args) -> int``; this module only wires them up and turns
bad input into a one-line message and a non-zero exit.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, help); modules are imported only when their command runs
COMMANDS = {
    "massprops": ("solidray.massprops", "volume, centre of mass and inertia of a STEP file's solids by ray casting"),
    "convergence": ("solidray.convergence", "error against run time, solidray vs trimesh on a tessellation, reference OCCT"),
    "render-patch": ("solidray.render", "reproduce the paper's images of one bicubic patch"),
    "chip-estimate": ("solidray.chip_model", "the chip's speed and I/O estimates from measured subdivision counts"),
    "show": ("solidray.viz", "draw a model's patches, rays, inside spans and result boxes (a window, or --screenshot OUT.png headless)"),
}

EXIT_BAD_INPUT = 2


class UsageError(ValueError):
    """Bad command-line input: reported as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """argparse, with bad usage reported as one line (naming ``-h`` for the usage) rather
    than the usage block and then the line: the same shape as every other bad input.
    Subcommand parsers are of this class too (``add_subparsers`` makes them so)."""

    def error(self, message):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} -h)\n")


def _parser(argv):
    parser = _Parser(
        prog="solidray",
        description="Mass properties of solids bounded by bicubic patches, by ray casting "
                    "on a software model of the Pulleyblank-Kapenga ray/patch chip.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    # Only the chosen command's module is imported
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name, (mod, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        if name == chosen or chosen is None or chosen not in COMMANDS:
            try:
                module = importlib.import_module(mod)
            except ModuleNotFoundError as exc:
                if exc.name != mod:
                    raise
                continue
            module.add_arguments(p)
            p.set_defaults(_module=module)
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = _parser(argv)
    args = parser.parse_args(argv)
    try:
        return int(args._module.run(args) or 0)
    except (ValueError, OSError) as exc:
        # Bad input of any kind: one line naming the problem, no traceback
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"solidray {args.command}: error: {msg}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("solidray: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
