"""The camera-model protocol shared by every model in :data:`panocal.models.MODELS`.

A model is a frozen dataclass. Each field is declared with :func:`param`, which records its unit,
the section of the calibration file it belongs to (``mirror`` or ``camera``) and whether it is part
of the fitted parameter vector ``params``. Serialisation, the parameter vector and validation are
derived from those declarations, so a model lists its parameters in exactly one place.
"""

from __future__ import annotations

import abc
import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.errors import ParameterError, ShapeError
from panocal.models.family import CalibrationFamily

__all__ = ["CameraModel", "param"]


def param(unit: str, section: str = "camera", *, fitted: bool = True, default: Any = dataclasses.MISSING,
          doc: str = ""):
    """Declare a model parameter.

    Parameters
    ----------
    unit : str
        Unit written to calibration files: ``"m"``, ``"px"``, ``"rad"``, ``"px/rad"``, ``"1"``.
    section : str
        Calibration-file section: ``"mirror"`` or ``"camera"``.
    fitted : bool
        Whether the value is part of :attr:`CameraModel.params` (the vector an optimiser sees).
        Options such as the rim radius are not.
    default
        Default value; fitted parameters normally have none.
    doc : str
        One-line description, shown in reports.
    """
    meta = {"unit": unit, "section": section, "fitted": fitted, "doc": doc}
    if default is dataclasses.MISSING:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class CameraModel(CalibrationFamily, abc.ABC):
    """Base class of the camera models.

    Subclasses set :attr:`name` and declare their parameters with :func:`param`; they implement
    ``project`` and ``unproject`` (and ``rays`` if they are not central). A family that
    ``panocal calibrate`` fits also declares what the calibration asks of it
    (:class:`~panocal.models.family.CalibrationFamily`).
    """

    name: ClassVar[str] = ""
    central: ClassVar[bool] = True

    # ---- parameter bookkeeping -------------------------------------------------------------
    @classmethod
    def fields_info(cls) -> list[dataclasses.Field]:
        return [f for f in dataclasses.fields(cls) if "unit" in f.metadata]

    @classmethod
    def param_names(cls) -> tuple[str, ...]:
        """Names of the fitted parameters, in the order of :attr:`params`."""
        return tuple(f.name for f in cls.fields_info() if f.metadata["fitted"])

    @classmethod
    def param_units(cls) -> dict[str, str]:
        """Unit of every declared field (fitted or option)."""
        return {f.name: f.metadata["unit"] for f in cls.fields_info()}

    @property
    def params(self) -> NDArray:
        """(P,) the fitted parameters in the order of :meth:`param_names`."""
        return np.array([float(getattr(self, n)) for n in self.param_names()])

    def with_params(self, params: ArrayLike) -> "CameraModel":
        """A copy with the fitted parameters replaced by ``params`` (P,)."""
        params = np.asarray(params, dtype=float)
        names = self.param_names()
        if params.shape != (len(names),):
            raise ShapeError(f"{self.name}: params must be ({len(names)},) [{', '.join(names)}], "
                             f"got {params.shape}")
        return dataclasses.replace(self, **{n: float(v) for n, v in zip(names, params)})

    def check_params(self) -> None:
        """Raise :class:`ParameterError` if a parameter is out of range. Called on construction."""

    def __post_init__(self) -> None:
        for f in self.fields_info():
            v = getattr(self, f.name)
            if v is None:
                continue
            arr = np.asarray(v, dtype=float)
            if not np.all(np.isfinite(arr)):
                raise ParameterError(f"{self.name}: {f.name} must be finite, got {v!r}")
        self.check_params()

    # ---- serialisation ---------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The model as calibration-file sections: ``{"model": name, "<section>": {...}, "units": {...}}``."""
        out: dict[str, Any] = {"model": self.name}
        units: dict[str, str] = {}
        for f in self.fields_info():
            v = getattr(self, f.name)
            if isinstance(v, tuple):
                v = [float(x) for x in v]
            elif v is not None:
                v = float(v)
            out.setdefault(f.metadata["section"], {})[f.name] = v
            units[f.name] = f.metadata["unit"]
        for sec, values in self.derived_values().items():
            out.setdefault(sec, {}).update(values)
        out["units"] = units
        return out

    def derived_values(self) -> dict[str, dict[str, float]]:
        """Values written for the reader's convenience and checked on load (e.g. the mirror's e)."""
        return {}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "CameraModel":
        """Build the model from the sections written by :meth:`to_dict`.

        Raises ``KeyError`` / ``TypeError`` / ``ValueError`` with a message naming the key; the
        calibration-file reader turns these into :class:`~panocal.errors.CalibrationFileError`.
        """
        kwargs = {}
        for f in cls.fields_info():
            sec = f.metadata["section"]
            section = d.get(sec)
            if not isinstance(section, dict):
                raise KeyError(f"missing section '{sec}'")
            if f.name not in section:
                if f.default is not dataclasses.MISSING:
                    continue
                raise KeyError(f"missing key '{sec}.{f.name}'")
            v = section[f.name]
            if v is None:
                kwargs[f.name] = None
                continue
            if isinstance(v, list):
                if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
                    raise TypeError(f"'{sec}.{f.name}' must be a list of numbers, got {v!r}")
                kwargs[f.name] = tuple(float(x) for x in v)
            elif isinstance(v, (int, float)) and not isinstance(v, bool):
                kwargs[f.name] = float(v)
            else:
                raise TypeError(f"'{sec}.{f.name}' must be a number, got {v!r}")
        units = d.get("units", {})
        if not isinstance(units, dict):
            raise TypeError("'units' must be an object")
        for name, unit in cls.param_units().items():
            if name in units and units[name] != unit:
                raise ValueError(f"'{name}' is in {units[name]!r}, but model '{cls.name}' expects {unit!r}")
        model = cls(**kwargs)
        for sec, values in model.derived_values().items():
            for k, v in values.items():
                got = d.get(sec, {}).get(k)
                if got is not None and not np.isclose(float(got), v, rtol=1e-9, atol=0):
                    raise ValueError(f"'{sec}.{k}' = {got} is inconsistent with the other parameters "
                                     f"(expected {v:.12g})")
        return model

    # ---- geometry (implemented by subclasses) ----------------------------------------------
    @abc.abstractmethod
    def project(self, p_cam: ArrayLike) -> NDArray:
        """Pixels (...,K) of points ``p_cam`` (...,3) in the model's frame; NaN where not imaged."""

    @abc.abstractmethod
    def unproject(self, q: ArrayLike) -> NDArray:
        """Unit ray directions (...,3) of pixels ``q`` (...,K); NaN where the pixel sees nothing."""

    def rays(self, q: ArrayLike) -> tuple[NDArray, NDArray]:
        """Origins (...,3) and unit directions (...,3) of the rays seen by pixels ``q``.

        Central models return zero origins (the projection centre).
        """
        d = self.unproject(q)
        return np.zeros_like(d), d
