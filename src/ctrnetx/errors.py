"""User-facing errors.

Any problem with a user's input (files, joint values, images, models) raises `InputError`.
The CLI turns it into a one-line message and exit code 2, without a traceback.
"""


class InputError(ValueError):
    """Bad user input; the message says what is wrong and how to fix it."""
