"""ASCII decimal numbers, as the CSV readers and the command line's options take them.

``float()`` and ``int()`` alone also take ``"1_000"``, other scripts' digits (``"١٢"``,
``"１２"``) and Unicode spaces: a number written so is a mistake (or a different number) to
refuse, not to guess.
"""

from __future__ import annotations

import re
import string

_SPACES = string.whitespace
_DECIMAL = re.compile(r"[+-]?(?:(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:e[+-]?[0-9]+)?|nan|inf(?:inity)?)",
                      re.ASCII | re.IGNORECASE)
_INTEGER = re.compile(r"[+-]?[0-9]{1,4000}", re.ASCII)
_DIGITS_HINT = "numbers are written with the ASCII digits 0-9, without '_' separators"


def _decimal(text: str, *, integer: bool = False) -> float | int:
    """The ASCII decimal number ``text`` (blanks around it allowed) as a float, or with
    ``integer`` as an int; else ``ValueError``, whose message is a hint for the user when the
    text looks like a number in another notation (and empty otherwise)."""
    core = text.strip(_SPACES)
    if (_INTEGER if integer else _DECIMAL).fullmatch(core):
        return int(core) if integer else float(core)
    foreign = not core.isascii() or "_" in core
    raise ValueError(_DIGITS_HINT if foreign else "")


def _hint(exc: ValueError) -> str:
    return f" ({exc})" if str(exc) else ""

