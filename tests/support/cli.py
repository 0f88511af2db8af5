"""The command line run in this process, as the tests of what it prints and returns run it."""

from __future__ import annotations

import cli


def run_cli(capsys, *args) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of the command line, in this process: an argparse error exits,
    the packages' errors return a status, and anything else would raise here (a traceback)."""
    try:
        status = cli.main([str(a) for a in args])
    except SystemExit as exit_:
        status = exit_.code
    captured = capsys.readouterr()
    return status, captured.out, captured.err
