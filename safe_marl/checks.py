"""Setting checks shared by the config dataclasses."""

from __future__ import annotations

import dataclasses
import math
from enum import StrEnum
from typing import Any, TypeVar

E = TypeVar("E", bound=StrEnum)


def require_finite(config: Any, allow_inf: tuple[str, ...] = ()) -> None:
    """Raise ``ValueError`` naming the first float setting of the dataclass ``config`` (or float
    in a list setting) that is NaN, or infinite where its name is not in ``allow_inf``: an
    infinite gain or a NaN distance would silently switch the shield off."""

    def floats(value: Any):
        if isinstance(value, float):
            yield value
        elif isinstance(value, list | tuple):
            for item in value:
                yield from floats(item)

    for field in dataclasses.fields(config):
        for value in floats(getattr(config, field.name)):
            if math.isnan(value) or (math.isinf(value) and field.name not in allow_inf):
                raise ValueError(
                    f"{type(config).__name__}.{field.name} must be finite"
                    f"{' or inf' if field.name in allow_inf else ''}, got "
                    f"{getattr(config, field.name)}"
                )


def choice(kind: type[E], value: str, name: str) -> E:
    """``value`` as a member of the choice ``kind``, or a ``ValueError`` naming the setting
    ``name`` and listing the choices."""
    try:
        return kind(value)
    except ValueError:
        raise ValueError(
            f"{name} must be one of {[m.value for m in kind]}, got {value!r}"
        ) from None
