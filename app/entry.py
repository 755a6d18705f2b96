"""The ``mtled`` command's entry point: the CLI imported inside the Ctrl-C guard, so an interrupt while NumPy,
SciPy and the app load ends with one ``error:`` line, not a traceback."""
import os
import signal
import sys


def main() -> int:
    try:
        from .cli import main as cli_main

        code = cli_main()
        recording = sys.modules.get("app.recording")
        if recording is not None and recording.UNRELEASABLE:  # see app/recording.py: end without releasing them
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
        return code
    except KeyboardInterrupt:
        print("error: interrupted; no result written", file=sys.stderr)
        return 128 + signal.SIGINT
