"""Typed parameters: built from plain nested dicts, checked at construction, errors naming the field."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from megovista_core.errors import InputError
from megovista_core.params import Params, bad


@dataclass(frozen=True, kw_only=True)
class Inner(Params):
    scale: float = 0.5
    sizes: tuple[int, ...] = (1, 2)
    mode: Literal["a", "b"] = "a"
    model: Path | None = None

    def validate(self) -> None:
        if not 0 < self.scale <= 1:
            raise bad("scale", "must be in (0, 1]")


@dataclass(frozen=True, kw_only=True)
class Outer(Params):
    inner: Inner = field(default_factory=Inner)
    count: int = 3
    name: str = "x"


def test_partial_nested_dicts_keep_the_defaults() -> None:
    p = Outer.from_dict({"inner": {"scale": 1, "sizes": [4, 5], "model": "/m.onnx"}})
    assert p.inner == Inner(scale=1.0, sizes=(4, 5), model=Path("/m.onnx")) and p.count == 3
    assert isinstance(p.inner.scale, float)
    assert Outer.from_dict(p.to_dict()) == p
    assert p.replace({"inner": {"mode": "b"}}).inner == Inner(scale=1.0, sizes=(4, 5), mode="b",
                                                               model=Path("/m.onnx"))


@pytest.mark.parametrize("data, where", [
    ({"inner": {"scal": 1}}, "st.inner.scal"),          # unknown field
    ({"inner": {"scale": "big"}}, "st.inner.scale"),    # wrong type
    ({"inner": {"scale": 2.0}}, "st.inner.scale"),      # out of range (validate)
    ({"inner": {"mode": "c"}}, "st.inner.mode"),        # not one of the literal's values
    ({"inner": {"sizes": [1, "2"]}}, "st.inner.sizes"),
    ({"count": True}, "st.count"),                      # a bool is not an int
    ({"count": 2.5}, "st.count"),
    ({"inner": 3}, "st.inner"),                         # a group needs an object
])
def test_bad_values_name_the_field(data, where) -> None:
    with pytest.raises(InputError) as e:
        Outer.from_dict(data, where="st")
    assert e.value.field == where and where in str(e.value)


def test_construction_checks_too_and_fields_are_keyword_only() -> None:
    with pytest.raises(InputError):
        Outer(count="3")
    with pytest.raises(TypeError):
        Inner(0.5)  # kw-only, like pycolmap's options
