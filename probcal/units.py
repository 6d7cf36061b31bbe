"""Units at the file boundary: every length and angle inside probcal is SI (m) and rad.

A dataset's ``arm.yaml`` states ``units: {length: m|mm, angle: rad|deg}``; that choice
applies to every length and angle of every file of the dataset (sigmas included).
Forces (N) and moments (N m) are never scaled.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LENGTH_TO_SI = {"m": 1.0, "mm": 1e-3}
ANGLE_TO_SI = {"rad": 1.0, "deg": np.pi / 180.0}


class UnitError(ValueError):
    """An unknown unit name."""


@dataclass(frozen=True)
class Units:
    """The length and angle unit of a dataset's files."""

    length: str = "m"
    angle: str = "rad"

    def __post_init__(self):
        if self.length not in LENGTH_TO_SI:
            raise UnitError(f"unknown length unit {self.length!r} (use one of: m, mm)")
        if self.angle not in ANGLE_TO_SI:
            raise UnitError(f"unknown angle unit {self.angle!r} (use one of: rad, deg)")

    @property
    def length_scale(self) -> float:
        """Multiply a file length by this to get metres."""
        return LENGTH_TO_SI[self.length]

    @property
    def angle_scale(self) -> float:
        """Multiply a file angle by this to get radians."""
        return ANGLE_TO_SI[self.angle]

    def scale(self, kind: str) -> float:
        """Scale to SI of a quantity kind: 'length', 'angle', 'compliance' (angle per
        length: a joint's deflection per metre of moment arm) or 'none'."""
        return {"length": self.length_scale, "angle": self.angle_scale,
                "compliance": self.angle_scale / self.length_scale, "none": 1.0}[kind]

    def name(self, kind: str) -> str:
        """The unit of a quantity kind as printed: 'mm', 'deg', 'deg/mm' (compliance), ''."""
        return {"length": self.length, "angle": self.angle,
                "compliance": f"{self.angle}/{self.length}", "none": ""}[kind]

    @property
    def shown(self) -> "Units":
        """The units a terminal table prints lengths in: mm for an arm in metres (its
        calibration errors are fractions of a millimetre, and engineers read mm), the arm's
        own otherwise; angles unchanged. Files always keep the arm's units."""
        return Units("mm", self.angle) if self.length == "m" else self

    def to_dict(self) -> dict:
        return {"length": self.length, "angle": self.angle}

    @classmethod
    def from_dict(cls, d) -> "Units":
        if d is None:
            return cls()
        if not isinstance(d, dict):
            raise UnitError("'units' must be a mapping like {length: m, angle: deg}")
        return cls(length=str(d.get("length", "m")), angle=str(d.get("angle", "rad")))


SI = Units("m", "rad")


def shown_length(value: float, unit: str) -> tuple[float, str]:
    """A length in the file unit ``unit`` as a terminal table prints it (:attr:`Units.shown`):
    the value and its unit name."""
    shown = Units(unit).shown
    return value * LENGTH_TO_SI[unit] / shown.length_scale, shown.length
