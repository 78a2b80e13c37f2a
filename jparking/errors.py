"""The exception the commands report in one line.

`UserError` is a mistake in what the user gave: a config value (`ConfigError`), a dataset
(`DatasetError`), a reference checkpoint (`ConversionError`), a run directory or checkpoint that
does not fit its config, a flag. Every command (README, "Commands") prints its message and exits
non-zero, as it does for a missing file (`FileNotFoundError`); any other exception is a bug and
keeps its traceback. It is a `ValueError`, so code that catches those keeps working.
"""


class UserError(ValueError):
    """Something the user gave cannot be used; the message says what and what was expected."""
