"""Reading a controller's PX4-named parameters from any mapping (the full ParamTable or a few overrides)."""

from __future__ import annotations

import math
from collections.abc import Mapping


def param_value(values: Mapping[str, float], name: str) -> float:
    """``values[name]`` as a finite float; a ValueError names the parameter otherwise."""
    raw = values[name]
    try:
        value = float(raw)
    except (TypeError, ValueError):
        raise ValueError(f"parameter {name}: must be a number, got {raw!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"parameter {name}: must be finite, got {raw!r}")
    return value


def merged_params(defaults: Mapping[str, float], params: Mapping[str, float]) -> dict[str, float]:
    """The keys of ``defaults``, taken from ``params`` where present (extra keys are ignored), validated."""
    values = {**defaults, **{k: params[k] for k in defaults if k in params}}
    return {k: param_value(values, k) for k in defaults}
