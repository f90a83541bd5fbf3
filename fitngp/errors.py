"""Project-wide error kinds that the CLI maps to exit codes (0 done, 1 job failed, 2 bad input)."""


class InputError(ValueError):
    """Bad input (a file, a field, an argument). The message names it and says what to do. Exit 2."""


class JobFailed(RuntimeError):
    """The job ran but could not finish; the message says why. Exit 1."""
