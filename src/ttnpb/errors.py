"""The project's error base class. The command line prints any TTNPBError as one clear line (no
traceback) and exits with status 2; every subclass's message says what is wrong and where."""


class TTNPBError(Exception):
    """Base of every error the user can cause (bad file, config, input, device reply)."""
