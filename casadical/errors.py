"""The one error type that casadical raises for bad input or an impossible request."""


class CalibrationError(ValueError):
    """Bad input (file, parameter, data) or a request a method cannot honour.

    The message names where the problem is (file, key path, row, parameter) and what is
    wrong, in one line, so that the command line can print it as it is.
    """
