"""The flight's set-up error, shared by the policy loader, the hardware builders, the runtime
and the calibration (``resform fly`` and ``calibrate-rc`` report it and exit non-zero)."""

from __future__ import annotations

__all__ = ["FlightError"]


class FlightError(RuntimeError):
    """The flight could not be set up (policy, mocap or link configuration)."""
