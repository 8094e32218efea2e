"""What every tiwm command line shares: one-line errors and their exit code."""

from __future__ import annotations

import argparse
import sys
from typing import NoReturn

from tiwm_data.core.errors import TiwmError

EXIT_ERROR = 2


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a bad option in one line (no usage dump), like every other error."""

    def error(self, message: str) -> NoReturn:
        program = self.prog.split()[0]  # subcommand parsers are named "tiwm-data build"
        self.exit(EXIT_ERROR, f"{program}: error: {message} (see {self.prog} --help)\n")


def report_error(program: str, exc: TiwmError) -> int:
    """Print a user error as one line on stderr and return the exit code for it."""
    message = " ".join(str(exc).split())
    # one write with its newline: ranks of one torchrun job share stderr, and print() would
    # write the text and the newline separately (unbuffered stderr), interleaving two messages
    sys.stderr.write(f"{program}: error: {message}\n")
    sys.stderr.flush()
    return EXIT_ERROR
