"""The one exception type for user errors: bad files, keys, topics and parameters.

Its message is a single line that names the file, key or topic. Command-line tools
print it without a traceback and exit non-zero (see :mod:`virtual_gyro.cli`).
"""


class UserError(Exception):
    """A problem with the user's input, reported as one line, never as a traceback."""
