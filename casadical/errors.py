"""The error casadical raises for bad input or an impossible request, and its one kind
for a method's own limit."""


class CalibrationError(ValueError):
    """Bad input (file, parameter, data) or a request a method cannot honour.

    The message names where the problem is (file, key path, row, parameter) and what is
    wrong, in one line, so that the command line can print it as it is.
    """


class MethodLimit(CalibrationError):  # noqa: N818 - a limit, not an error of the input
    """A valid request that a method cannot honour (the constrained method's basis rules
    do not reach a relation set): not bad input, and the command line says so by an exit
    status of its own (9)."""
