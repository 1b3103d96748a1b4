"""The gate's two parameters, checked in one place for every command and the Python API."""

from __future__ import annotations

import math


def check_gate(gate: float | None) -> None:
    """γ0 must be a number in [0, 1] (γ is a probability); None means "not given"."""
    if gate is not None and not (isinstance(gate, int | float) and math.isfinite(gate)
                                 and 0.0 <= gate <= 1.0):
        raise ValueError(f"--gate must be a number in [0, 1], got {gate!r}")


def check_target_precision(target: float | None) -> None:
    """A target precision must be in (0, 1]: 0 accepts anything, above 1 is unreachable."""
    if target is not None and not (isinstance(target, int | float) and math.isfinite(target)
                                   and 0.0 < target <= 1.0):
        raise ValueError(f"--target-precision must be a number in (0, 1], got {target!r}")
