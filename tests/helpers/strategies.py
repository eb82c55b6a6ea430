"""Shared pieces of the property-based bad-input tests (hypothesis), wherever they live.

Every malformed image, CameraInfo, query request, parameter or checkpoint must get an error
of its module's own type whose message names the problem, never another exception
(IndexError, struct.error, a numpy or Pillow error...), and the object it was given to goes
on working. The tests sit in the test file of the module they feed (test_conversions,
test_pipeline, test_query, test_poi_params, test_params, test_checkpoint), each with a
`max_examples` of its own; `CASES` is their common setting (derandomized, no deadline).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import pytest
from hypothesis import HealthCheck
from hypothesis import strategies as st

__all__ = ["CASES", "any_float", "junk", "junk_scalar", "names_one_of", "raises_exactly"]

# deadline=None: examples that run the model take tens of ms on two shared cores.
CASES: dict[str, Any] = dict(
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

any_float = st.floats(allow_nan=True, allow_infinity=True)
junk_scalar = st.one_of(st.none(), st.booleans(), st.integers(), any_float, st.text(max_size=6), st.binary(max_size=4))
junk = st.recursive(
    junk_scalar,
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=3), inner, max_size=3)),
    max_leaves=6,
)


def raises_exactly(kind: type, call: Callable, *args: Any, **kw: Any) -> BaseException:
    """The exception `call` raises, which must be exactly `kind` (not a subclass, not another)."""
    with pytest.raises(Exception) as info:
        call(*args, **kw)
    assert type(info.value) is kind, f"{type(info.value).__name__}: {info.value}"
    return info.value


def names_one_of(message: str, words: Iterable[str]) -> None:
    words = list(words)
    assert any(w in message for w in words), f"{message!r} names none of {words}"
