"""The checks every config dataclass runs on its values: mode strings against their choices, numbers against
their ranges, each error naming the key."""

from __future__ import annotations

import math

from histscene.errors import HistsceneError


class ConfigError(HistsceneError):
    """A scene config that cannot be used; the message names the file and the key."""


def check_choices(cls, values: dict, where: str) -> None:
    """ConfigError naming ``where`` and the key when a mode string in ``values`` is not one of ``cls.CHOICES``."""
    for key, choices in getattr(cls, "CHOICES", {}).items():
        if key in values and values[key] not in choices:
            raise ConfigError(f"{where}.{key} {values[key]!r} must be one of {', '.join(choices)}")


def check_ranges(cls, values: dict, where: str) -> None:
    """ConfigError naming ``where`` and the key when a number in ``values`` lies outside ``cls.RANGES``.

    ``RANGES`` maps a field to (low, high, low_open): the value must be finite, ≥ low (> low when low_open)
    and ≤ high (None: no bound).
    """
    for key, (low, high, low_open) in getattr(cls, "RANGES", {}).items():
        if key not in values:
            continue
        v = values[key]
        try:
            finite = math.isfinite(v)
        except OverflowError:  # an integer too large for a float
            finite = False
        bad = not finite or (v <= low if low_open else v < low) or (high is not None and v > high)
        if bad:
            rel = ">" if low_open else "≥"
            span = f"{rel} {low:g}" + (f" and ≤ {high:g}" if high is not None else "")
            raise ConfigError(f"{where}.{key} {v!r} must be a finite number {span}")
