"""The fast constructor of the frozen result records builds what the dataclass's own would."""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest

from deformopt._records import fast_init
from deformopt.feasibility import FeasibilityReport
from deformopt.lte import DeformedTrajectory
from deformopt.retarget import Fallback, RetargetResult, Timings


def _pair(**params):
    """The same record class twice: with the dataclass's ``__init__`` and with fast_init's."""

    def make():
        @dataclasses.dataclass(frozen=True, **params)
        class Record:
            a: int
            b: np.ndarray
            c: float = 2.5
            d: list = dataclasses.field(default_factory=list)
            e: str = dataclasses.field(default="e", kw_only=True)
            self: str = dataclasses.field(default="s", kw_only=True)  # names the generated code could shadow
            _fid: int = dataclasses.field(default=0, kw_only=True)

            def __post_init__(self):
                if self.a < 0:
                    raise ValueError("a must be >= 0")

        return Record

    return make(), fast_init(make())


@pytest.mark.parametrize("eq", [True, False])
def test_same_signature_values_and_behaviour(eq):
    plain, fast = _pair(eq=eq)
    assert str(inspect.signature(plain.__init__)) == str(inspect.signature(fast.__init__))
    b = np.arange(3.0)
    for args, kwargs in [((1, b), {}), ((1, b, 4.0), {"e": "x"}), ((), {"a": 2, "b": b, "d": [1], "self": "x", "_fid": 3})]:
        p, f = plain(*args, **kwargs), fast(*args, **kwargs)
        assert (p.a, p.c, p.e) == (f.a, f.c, f.e)
        assert f.b is b and f.d == p.d
        assert repr(p).replace(plain.__qualname__, "R") == repr(f).replace(fast.__qualname__, "R")
    # every default factory call gives a new object, as the dataclass's init does
    assert fast(1, b).d is not fast(1, b).d
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast(1, b).a = 3
    with pytest.raises(ValueError, match="a must be"):
        fast(-1, b)
    with pytest.raises(TypeError):
        fast(1, b, 4.0, [], "e")  # e is keyword-only, as in the dataclass
    with pytest.raises(TypeError):
        fast(1)  # b is required
    assert dataclasses.replace(fast(1, b), a=7).a == 7
    if eq:
        assert fast(1, b) != fast(2, b)


def test_unsupported_records_are_refused_when_defined():
    @dataclasses.dataclass
    class Mutable:
        a: int

    @dataclasses.dataclass(frozen=True)
    class NotInit:
        a: int
        b: int = dataclasses.field(default=0, init=False)

    @dataclasses.dataclass(frozen=True)
    class WithInitVar:
        a: int
        scale: dataclasses.InitVar[float] = 1.0

        def __post_init__(self, scale):
            pass

    @dataclasses.dataclass(frozen=True, slots=True)
    class Slotted:
        a: int

    for cls in (Mutable, NotInit, WithInitVar, Slotted):
        with pytest.raises(TypeError):
            fast_init(cls)


@pytest.mark.parametrize("cls", [FeasibilityReport, DeformedTrajectory, RetargetResult, Timings, Fallback])
def test_the_records_keep_their_dataclass_signature(cls):
    """Each record's __init__ takes its fields, in order, with their defaults."""
    params = list(inspect.signature(cls.__init__).parameters.values())[1:]
    fields = dataclasses.fields(cls)
    assert [p.name for p in params] == [f.name for f in fields]
    for p, f in zip(params, fields):
        if f.default is not dataclasses.MISSING:
            assert p.default is f.default
        elif f.default_factory is dataclasses.MISSING:
            assert p.default is inspect.Parameter.empty
