"""Frozen result records that are cheap to build (the online path builds several per call).

A frozen dataclass's generated ``__init__`` stores every field through ``object.__setattr__``,
about 0.2 us a field on CPython 3.11.  One accepted :func:`deformopt.retarget` call builds five
such records (the deformed trajectory, the feasibility report, a fallback entry, the timings
and the result: 61 fields), about 12 us of a 170 us call.  :func:`fast_init` gives a frozen
dataclass an ``__init__`` with the same signature that writes the instance's ``__dict__``
directly.  The class stays a frozen dataclass: assignment still raises
``FrozenInstanceError``, and ``fields``, ``replace``, ``repr`` and ``__post_init__`` behave as
before.
"""

from __future__ import annotations

import dataclasses
import inspect

__all__ = ["fast_init"]


def fast_init(cls):
    """Class decorator (put it above ``@dataclass(frozen=True)``): a faster ``__init__``.

    Supports what the records here use: positional-or-keyword and keyword-only fields, plain
    defaults, ``default_factory`` and ``__post_init__`` without init-only variables.  Anything
    else raises ``TypeError`` when the class is defined, so an unsupported record cannot be
    built wrongly.
    """
    if not dataclasses.is_dataclass(cls) or not cls.__dataclass_params__.frozen:
        raise TypeError(f"fast_init needs a frozen dataclass, got {cls!r}")
    if "__slots__" in cls.__dict__:
        raise TypeError(f"{cls.__name__}: fast_init writes the instance __dict__ (no __slots__)")
    fields = dataclasses.fields(cls)
    names = [f.name for f in fields]
    if any(not f.init for f in fields):
        raise TypeError(f"{cls.__name__}: fields with init=False are not supported by fast_init")
    expected = list(inspect.signature(cls.__init__).parameters)[1:]
    if expected != names:  # e.g. InitVar pseudo-fields
        raise TypeError(f"{cls.__name__}: its __init__ takes {expected}, not its fields; fast_init does not support that")
    # The generated code's own names (self, its dict, the sentinel, defaults, factories)
    # get a prefix no field name starts with, so that no field can shadow them.
    pre = "_fi"
    while any(n.startswith(pre) for n in names):
        pre += "_"
    namespace = {f"{pre}missing": dataclasses.MISSING}
    positional, keyword, body = [], [], []
    for f in fields:
        if f.default is not dataclasses.MISSING:
            namespace[f"{pre}default_{f.name}"] = f.default
            param = f"{f.name}={pre}default_{f.name}"
        elif f.default_factory is not dataclasses.MISSING:
            namespace[f"{pre}factory_{f.name}"] = f.default_factory
            param = f"{f.name}={pre}missing"
            body.append(f"    if {f.name} is {pre}missing:\n        {f.name} = {pre}factory_{f.name}()")
        else:
            param = f.name
        (keyword if f.kw_only else positional).append(param)
        body.append(f"    {pre}d[{f.name!r}] = {f.name}")
    if hasattr(cls, "__post_init__"):
        body.append(f"    {pre}self.__post_init__()")
    params = ", ".join([f"{pre}self", *positional, *(["*", *keyword] if keyword else [])])
    source = f"def __init__({params}):\n    {pre}d = {pre}self.__dict__\n" + "\n".join(body) + "\n"
    exec(source, namespace)  # noqa: S102 - generated from the dataclass's own field names
    init = namespace["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__doc__ = cls.__init__.__doc__
    init.__signature__ = inspect.signature(cls.__init__)  # help() shows the dataclass's own
    cls.__init__ = init
    return cls
