"""``shadowcarve COMMAND ...``: parse and call the library; exit 0, or 2 on bad input (one
line on stderr). Library errors name parameters; :func:`flag_of` maps them to flags, here
only. ``synth`` and ``demo`` are ``data_synth``'s plug-ins (entry-point group
``shadowcarve.commands``), loaded only when asked for."""

import os
import sys
from importlib.metadata import entry_points

from ..errors import InputError, plain_warnings, printable, tolerant_streams
from ..io.files import Terminated, signals_end_cleanly
from .flags import flag_of, flags_in
from .parser import BUILT_IN, build_parser

__all__ = ["main", "flag_of", "plugins"]

def plugins():
    """Entry points of the group ``shadowcarve.commands`` by command name (not loaded)."""
    return {ep.name: ep for ep in entry_points(group="shadowcarve.commands")}


def _parser_for(argv):
    wanted = set(plugins())
    if argv and argv[0] in wanted:
        wanted = {argv[0]}
    elif argv and argv[0] in BUILT_IN:
        wanted = set()                          # a built-in command: load no plug-in
    return build_parser({name: ep.load() for name, ep in plugins().items() if name in wanted})


def main(argv=None):
    """Entry point of the ``shadowcarve`` command; returns the exit status."""
    plain_warnings()                  # one line each; none from numba or matplotlib
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = _parser_for(argv)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    prefix = f"shadowcarve {args.command}"
    tolerant_streams(sys.stdout, sys.stderr)    # file names the terminal cannot show
    try:
        with signals_end_cleanly():
            return _run(args, prefix)
    except Terminated as err:
        print(f"{prefix}: {err.text}", file=sys.stderr)
        raise


def _run(args, prefix):
    """Call the command; InputError and OSError become one line and status 2."""
    try:
        return args.func(args)
    except InputError as err:
        flag = flag_of(err.param, args.subparser) if err.param else None
        text = f"{flag}: {err.detail}" if flag else str(err)
        print(printable(f"{prefix}: error: {flags_in(text, args.subparser)}"), file=sys.stderr)
        return 2
    except BrokenPipeError:                     # `shadowcarve info X | head`
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as err:
        print(printable(f"{prefix}: error: {err}"), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prefix}: interrupted", file=sys.stderr)
        return 130
