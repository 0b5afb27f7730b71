"""Strict keys in robot descriptions: an unknown key is an error that suggests the closest valid one.

A misspelt key (``kp_mx`` for ``kp_max``) would otherwise be ignored silently and the default
used instead, so every table of a description is checked against its vocabulary.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable

from ..errors import RobotDescriptionError

__all__ = ["reject_unknown_keys"]


def reject_unknown_keys(table: dict, allowed: Iterable[str], where: str, what: str = "key") -> None:
    """Raise for the first key of ``table`` that is not in ``allowed``.

    Parameters
    ----------
    table : dict
        A parsed TOML table.
    allowed : iterable of str
        Its valid keys.
    where : str
        Prefix naming the file and the table, e.g. ``"scara.toml: control"``; the key is
        appended with a dot (or after ``": "`` when ``where`` ends with ``":"``).
    what : str
        What a key is in this table (``"key"``, ``"effect"``, ``"parameter"``), for the message.

    Raises
    ------
    RobotDescriptionError
        Naming the file, the dotted key and the closest valid key (``difflib``), e.g.
        ``scara.toml: control.kp_mx: unknown key; did you mean 'kp_max'? (valid: kp, kp_max, kp_min, kv)``.
    """
    allowed = sorted(allowed)
    for key in table:
        if key in allowed:
            continue
        close = difflib.get_close_matches(str(key), allowed, n=1, cutoff=0.6)
        hint = f"did you mean {close[0]!r}? " if close else ""
        field = f"{where} {key}" if where.endswith(":") else f"{where}.{key}"
        raise RobotDescriptionError(f"{field}: unknown {what}; {hint}(valid: {', '.join(allowed) or 'none'})")
