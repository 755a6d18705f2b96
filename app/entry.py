"""The ``mtled`` command's entry point: the CLI imported inside the Ctrl-C guard, so an interrupt while NumPy,
SciPy and the app load ends with one ``error:`` line, not a traceback."""
import os
import signal
import sys


_INTERRUPTED: list = []  # SIGINTs received, to tell an interrupted import from a broken one


def _on_sigint(signum, frame):
    _INTERRUPTED.append(signum)
    raise KeyboardInterrupt


def main() -> int:
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:  # not when started with SIGINT ignored
        signal.signal(signal.SIGINT, _on_sigint)
    try:
        from .cli import main as cli_main

        if _INTERRUPTED:  # a Ctrl-C inside a callback during the imports (importlib's) is printed and ignored there
            raise KeyboardInterrupt
        code = cli_main()
        recording = sys.modules.get("fuzzy_mtled.app.recording")
        if recording is not None and recording.UNRELEASABLE:  # see app/recording.py: end without releasing them
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
        return code
    except KeyboardInterrupt:
        print("error: interrupted; no result written", file=sys.stderr)
        return 128 + signal.SIGINT
    except ImportError:
        # Ctrl-C while Taichi's extension loads comes out of it as "ImportError: initialization failed"
        if not _INTERRUPTED:
            raise
        print("error: interrupted; no result written", file=sys.stderr)
        return 128 + signal.SIGINT
