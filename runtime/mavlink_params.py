"""The online loop's live-tunable parameters, by the names a ground station sees (MAVLink PARAM_*).

Every parameter travels as MAV_PARAM_TYPE_REAL32 (one float, no ArduPilot/PX4 integer-encoding
split) and has a closed range; a value outside it, a non-finite value or a non-integer for an
integral parameter is refused and the current value stays. Names are <= 16 characters (the
PARAM_VALUE ``param_id`` field) and start with ``INT_`` so they sort together in a
ground station's parameter list:

==============  ===========================================  ==============  ============
name            what it changes                              range           default
==============  ===========================================  ==============  ============
INT_WRITE_RATE  gamma_w, sharpness of the memory's writes     0.1 .. 100      the bundle's
INT_READ_RATE   gamma_r, sharpness of the memory's reads      0.1 .. 100      the bundle's
INT_THR_K       threshold = median + k x MAD (derives again)  0 .. 100        --threshold-k
INT_THRESHOLD   event threshold on the signal (fixes it)      0 .. 1000       --threshold
INT_REARM       hysteresis: re-arm below median + this x      -1 .. 1         --rearm
                (threshold - median); negative = off
INT_MIN_GAP     minimum seconds between events                0 .. 3600       --min-gap
INT_BUDGET      at most this many events per minute, 0 = off  0 .. 1000 (int) --budget
INT_STREAM_HZ   NAMED_VALUE_FLOAT INT_SCORE rate, 0 = off     0 .. 5          --score-rate
INT_GEO_AGE     oldest position (s) used for a geotag         0.1 .. 10       --geotag-max-age
==============  ===========================================  ==============  ============

The event detector's parameters (INT_THRESHOLD to INT_BUDGET) are ``runtime.events.DETECTOR_PARAMS``;
INT_THRESHOLD, INT_THR_K and INT_REARM exist only with the threshold policy. While the online
threshold warms up (no calibration, first frames) INT_THRESHOLD reads as its maximum: nothing fires.
INT_REARM reads -1 while the hysteresis is off, so a persisted "off" comes back off.

``set`` changes the running loop and must run on the loop thread (the MAVLink link posts it
there, between frames); ``values()`` is what is persisted with the memory state (the state's
``extra["params"]``) and ``restore`` applies it again on resume.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from vismem.core.memory_config import RATE_RANGE  # the rates a bundle may carry are the rates one may tune
from vismem.runtime.events import DETECTOR_PARAMS, DetectorParam

__all__ = ["ParamSpec", "LiveParameters", "PARAM_ID_LENGTH", "EXTRA_KEY", "PARAM_RANGES"]

PARAM_ID_LENGTH = 16
EXTRA_KEY = "params"  # where values() goes in the memory state's extra metadata
#: The closed range of each tunable parameter, written once: the command-line flags that set
#: the same values (``vismem run --threshold`` ...) take theirs from here.
PARAM_RANGES: dict[str, tuple[float, float]] = {
    "INT_WRITE_RATE": RATE_RANGE,
    "INT_READ_RATE": RATE_RANGE,
    **{param.name: (param.minimum, param.maximum) for param in DETECTOR_PARAMS},
    "INT_STREAM_HZ": (0.0, 5.0),
    "INT_GEO_AGE": (0.1, 10.0),
}

_LOG = logging.getLogger("vismem.runtime.mavlink_params")


@dataclass(frozen=True)
class ParamSpec:
    """One tunable parameter: its MAVLink name, closed range and whether it must be an integer."""

    name: str
    minimum: float
    maximum: float
    description: str
    integral: bool = False

    def check(self, value: Any) -> str | None:
        """Why ``value`` is refused, or None if it is acceptable."""
        if isinstance(value, bool):
            return f"{self.name} must be a number, got {value!r}"
        try:
            number = float(value)
        except (TypeError, ValueError):
            return f"{self.name} must be a number, got {value!r}"
        if not math.isfinite(number):
            return f"{self.name} must be finite, got {value!r}"
        if not self.minimum <= number <= self.maximum:
            return f"{self.name} must be in [{self.minimum:g}, {self.maximum:g}], got {number:g}"
        if self.integral and number != round(number):
            return f"{self.name} must be an integer, got {number:g}"
        return None


def _detector_entry(
    detector: Any, param: DetectorParam
) -> tuple[ParamSpec, Callable[[], float], Callable[[float], None]]:
    """One detector parameter: its spec, a getter (None: ``DetectorParam.number``, the maximum
    during the online warm-up, -1 for INT_REARM off) and a setter (``DetectorParam.attribute_value``;
    INT_THRESHOLD says who set it)."""
    spec = ParamSpec(param.name, param.minimum, param.maximum, param.description, param.integral)

    def get() -> float:
        return param.number(getattr(detector, param.attribute))

    def set_value(value: float) -> None:
        if param.attribute == "threshold":
            detector.set_threshold(value, param.name)
        else:
            setattr(detector, param.attribute, param.attribute_value(value))

    return spec, get, set_value


class LiveParameters:
    """The tunable parameters of one :class:`~vismem.runtime.loop.OnlineLoop`, by MAVLink name.

    The memory rates and the policy's limits live in the loop's objects (read back from there,
    so a value set directly on them is reported truthfully); the geotag age limit lives in the
    loop's VehicleState (``loop.vehicle.max_age_s``), and only while the loop has none (no
    position source, nothing geotagged) is it kept here, to be persisted; the score stream rate
    is kept here for the MAVLink link to read.
    """

    def __init__(self, loop: Any, stream_hz: float = 2.0, geotag_max_age_s: float = 1.0) -> None:
        self.loop = loop
        self.stream_hz = 0.0
        self._unattached_max_age_s = 1.0  # INT_GEO_AGE while the loop has no VehicleState
        detector = loop.detector
        table: list[tuple[ParamSpec, Callable[[], float], Callable[[float], None]]] = [
            (
                ParamSpec("INT_WRITE_RATE", *PARAM_RANGES["INT_WRITE_RATE"], "memory writing rate gamma_w"),
                lambda: loop.memory.writing_rate,
                lambda v: setattr(loop.memory, "writing_rate", v),
            ),
            (
                ParamSpec("INT_READ_RATE", *PARAM_RANGES["INT_READ_RATE"], "memory reading rate gamma_r"),
                lambda: loop.memory.reading_rate,
                lambda v: setattr(loop.memory, "reading_rate", v),
            ),
        ]
        table += [
            _detector_entry(detector, param)
            for param in DETECTOR_PARAMS
            if detector.uses_threshold or not param.threshold_only
        ]
        table += [
            (
                ParamSpec(
                    "INT_STREAM_HZ", *PARAM_RANGES["INT_STREAM_HZ"], "INT_SCORE stream rate (Hz), 0 = off"
                ),
                lambda: self.stream_hz,
                lambda v: setattr(self, "stream_hz", float(v)),
            ),
            (
                ParamSpec(
                    "INT_GEO_AGE", *PARAM_RANGES["INT_GEO_AGE"], "oldest position used for a geotag (s)"
                ),
                self._geotag_max_age,
                self._set_geotag_max_age,
            ),
        ]
        for spec, _, _ in table:
            assert len(spec.name) <= PARAM_ID_LENGTH, spec.name
        self._specs = {spec.name: spec for spec, _, _ in table}
        self._getters = {spec.name: getter for spec, getter, _ in table}
        self._setters = {spec.name: setter for spec, _, setter in table}
        self._order = [spec.name for spec, _, _ in table]
        for name, value in (("INT_STREAM_HZ", stream_hz), ("INT_GEO_AGE", geotag_max_age_s)):
            problem = self._specs[name].check(value)
            if problem:
                raise ValueError(problem)
            self._setters[name](float(value))

    def _geotag_max_age(self) -> float:
        vehicle = getattr(self.loop, "vehicle", None)
        return vehicle.max_age_s if vehicle is not None else self._unattached_max_age_s

    def _set_geotag_max_age(self, value: float) -> None:
        vehicle = getattr(self.loop, "vehicle", None)
        if vehicle is not None:
            vehicle.max_age_s = float(value)
        else:
            self._unattached_max_age_s = float(value)

    # -- lookup -----------------------------------------------------------------------------

    def names(self) -> list[str]:
        """Parameter names in their fixed order (the PARAM_VALUE ``param_index``)."""
        return list(self._order)

    def __contains__(self, name: object) -> bool:
        return name in self._specs

    def __len__(self) -> int:
        return len(self._order)

    def index(self, name: str) -> int:
        return self._order.index(name)

    def get(self, name: str) -> float:
        """The current value as the float a PARAM_VALUE carries."""
        return float(self._getters[name]())

    def values(self) -> dict[str, float]:
        """All current values by name (what is persisted with the state)."""
        return {name: self.get(name) for name in self._order}

    def check(self, name: str, value: Any) -> str | None:
        """Why setting ``name`` to ``value`` would be refused, or None."""
        if name not in self._specs:
            return f"unknown parameter {name!r}"
        return self._specs[name].check(value)

    # -- change (loop thread) ---------------------------------------------------------------

    def set(self, name: str, value: Any) -> float:
        """Apply a value to the running loop; returns the value now in effect. Raises ValueError."""
        problem = self.check(name, value)
        if problem:
            raise ValueError(problem)
        try:
            self._setters[name](float(value))
        except Exception as error:  # the loop object's own validation (e.g. the engine's)
            raise ValueError(f"{name}: {error}") from None
        return self.get(name)

    def restore(self, saved: Any) -> dict[str, float]:
        """Apply persisted values (a dict by name); unknown names or refused values are skipped
        with a warning. Returns what was applied."""
        applied: dict[str, float] = {}
        if not isinstance(saved, dict):
            return applied
        # in the table's order (INT_THR_K before INT_THRESHOLD), whatever order the state kept
        ordered = sorted(
            saved.items(), key=lambda item: self._order.index(item[0]) if item[0] in self else -1
        )
        for name, value in ordered:
            if name not in self._specs:
                _LOG.warning("ignoring the saved parameter %s (not a parameter of this loop)", name)
                continue
            try:
                applied[name] = self.set(name, value)
            except ValueError as error:
                _LOG.warning("ignoring the saved parameter: %s", error)
        return applied
