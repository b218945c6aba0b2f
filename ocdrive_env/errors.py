"""The one error type of ``ocdrive_env`` for user-facing failures."""


class OCDriveError(ValueError):
    """Bad user input to the OCDrive world: the message names the value given and what is accepted."""


def check_choice(name: str, value, choices) -> None:
    """Raise :class:`OCDriveError` unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise OCDriveError(f"{name}={value!r} is not valid; choose one of {sorted(map(str, choices))}")


def check_range(name: str, value, low, high, *, low_open: bool = False) -> None:
    """Raise :class:`OCDriveError` unless ``low <= value <= high`` (``low < value`` if ``low_open``)."""
    try:
        ok = (value > low if low_open else value >= low) and value <= high
    except TypeError:
        ok = False
    if not ok or value != value:  # NaN
        bracket = "(" if low_open else "["
        raise OCDriveError(f"{name}={value!r} is out of range; expected a number in {bracket}{low}, {high}]")
