"""The one error type preprocessing raises for bad input."""


class InputError(ValueError):
    """Bad input: the message is one line naming the file, key, value or position at fault.

    The app turns it into ``error: <message>`` and exit status 2.
    """
