"""The ``mtled`` command's entry point: the CLI imported inside the Ctrl-C guard, so an interrupt while NumPy,
SciPy and the app load ends with one ``error:`` line, not a traceback."""
import signal
import sys


def main() -> int:
    try:
        from .cli import main as cli_main

        return cli_main()
    except KeyboardInterrupt:
        print("error: interrupted; no result written", file=sys.stderr)
        return 128 + signal.SIGINT
