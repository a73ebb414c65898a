"""What a calibration asks of a camera-model family, declared by the family itself.

``panocal calibrate`` fits any model of :data:`panocal.models.MODELS` whose class sets
``calibratable = True``, and reads its numbers, only through this interface
(:class:`CalibrationFamily`, a base of every :class:`~panocal.models.base.CameraModel`). Everything a
family knows lives in its own class and nowhere else: its solver vector θ and θ's bounds, the θ
entries it fixes (a paraboloid's ξ = 1) or a datasheet fixes (a hyperbola's ξ from b/a), the
optional terms it allows and the θ entries each frees, its starts, its conversion from and to the
unified parameters (ξ, γ, c and distortion on the unified plane) other families start from, its
size and how a datasheet value fixes it, its physical numbers with their 1-sigmas, its one-line
summary, its report text and its calibration-file ranges. The fitter, the model selection, the
report, the calibration file, the exports and the other consumers iterate over
:data:`~panocal.models.MODELS` and ask; none of them tests a family's name
(``tests/models/test_family_protocol.py`` reads the library with ``ast`` and fails on one that does).

Terms are named alike in every family: ``"tilt"`` (a lens tilt), ``"radial"`` and
``"tangential"`` (lens distortion) and ``"offset"`` (a lens offset from the mirror's focus: not
central, and only at a metric size). A family lists those it has in :attr:`fit_terms`.

A datasheet (``prior``) is duck-typed: any object with the attributes of
:class:`panocal.calibration.fit.MirrorPrior` (``a``, ``b``, ``e``, ``rim_radius``, ``b_over_a``,
``implied_ratio()``, ``has_scale``, ``describe()``).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

__all__ = ["CalibrationFamily", "calibratable_families"]


class CalibrationFamily:
    """The calibration's view of a model family; defaults describe a family that is not calibrated."""

    # ---- what the family is ------------------------------------------------------------------
    #: whether ``panocal calibrate`` fits this family
    calibratable: ClassVar[bool] = False
    #: the order model selection tries the families in (physical families first, the generic last)
    selection_rank: ClassVar[int] = 100
    #: what the family is, in one phrase (the report's model row, the ambiguity note)
    phrase: ClassVar[str] = ""
    #: True for a model of a device (a mirror with its lens, a fisheye lens) whose numbers it
    #: reports; False for a generic model that maps rays to pixels and claims no device
    claims_device: ClassVar[bool] = True
    #: whether the family's images show the lens' own reflection at the centre (a mirror camera's dark
    #: disc): True, False (a lens, which has none) or None (it says nothing either way)
    shows_lens_reflection: ClassVar[bool | None] = None
    #: the lens whose projection this family's is exactly, in one phrase ("" for none): where the
    #: images show no lens reflection, nothing in them says mirror, and the honesty step names the lens
    #: family fitted beside it as one the images cannot tell from it (docs/maths.md §12)
    lens_equivalent: ClassVar[str] = ""
    #: whether the family has a size a datasheet value fixes (a mirror's); a lens or a generic model has none
    has_size: ClassVar[bool] = False
    #: what the scale note says when there is no size at all
    no_size_note: ClassVar[str] = "none: the model has no size to fix"

    # ---- the solver's vector -------------------------------------------------------------------
    #: names of the entries of ``theta``, the vector ``project_with_gradients`` differentiates
    theta_names: ClassVar[tuple[str, ...]] = ()
    #: θ entries every fit of the family frees (unless the family or a datasheet fixes them)
    base_theta: ClassVar[tuple[str, ...]] = ()
    #: θ entries the family itself fixes, with their value (a paraboloid's ξ = 1)
    fixed_theta: ClassVar[dict[str, float]] = {}
    #: optional term -> the θ entries (or :attr:`extra_names`) it frees, in the order model selection tries them
    fit_terms: ClassVar[dict[str, tuple[str, ...]]] = {}
    #: the terms every fit of the family has (the generic model's radial distortion)
    base_terms: ClassVar[tuple[str, ...]] = ()
    #: terms that need the mirror's metric size (a datasheet value)
    metric_terms: ClassVar[tuple[str, ...]] = ()
    #: fitted values that are not θ entries (a lens offset, which makes the camera non-central)
    extra_names: ClassVar[tuple[str, ...]] = ()
    #: the solver's bounds on θ entries (name -> (low, high))
    theta_bounds: ClassVar[dict[str, tuple[float, float]]] = {}
    #: the θ entries of the image centre, which a lens tilt replaces by the axis' image
    centre_names: ClassVar[tuple[str, str]] = ("cx", "cy")

    # ---- the calibration file and the report ---------------------------------------------------
    #: calibration-file ranges of the family's own parameters: name -> (low, high, low_open)
    file_ranges: ClassVar[dict[str, tuple[float, float, bool]]] = {}
    #: the report's parameter rows: name -> (unit, meaning), in the order shown
    report_doc: ClassVar[dict[str, tuple[str, str]]] = {}
    #: the device's numbers whose 1-sigma must cover the truth (or that are reported as not
    #: determined, with their range): a hyperbola's f and b/a
    physical_names: ClassVar[tuple[str, ...]] = ()
    #: the unit a length is printed in at a relative scale
    relative_unit: ClassVar[str] = "relative"
    #: physical limits of θ entries beyond the solver's bounds (a hyperbola's xi below 1 - 1e-4, where
    #: f and b/a still describe a mirror): where the ranges of the physical numbers end
    physical_bounds: ClassVar[dict[str, tuple[float, float]]] = {}
    #: why the views may not determine the physical numbers, and what would (the report and the file say it)
    degeneracy_note: ClassVar[str] = "these views do not separate the model's numbers; more views, nearer the rim"

    # ---- choosing and fitting ------------------------------------------------------------------
    @classmethod
    def check_prior(cls, prior) -> None:
        """Raise :class:`~panocal.errors.ParameterError` for datasheet values the family cannot take."""

    @classmethod
    def tried_with(cls, prior) -> bool:
        """Whether model selection tries the family with these datasheet values (a mirror's a, b, e
        describe a hyperbola: no other family is tried with them)."""
        try:
            cls.check_prior(prior)
        except ValueError:
            return False
        return True

    @classmethod
    def implausible_with(cls, circle) -> str | None:
        """Why the images' rim and hole circles (``circle``: ``ok``, ``rim_radius_px``,
        ``hole_radius_px``, or None) rule the family out, or None."""
        return None

    @classmethod
    def terms_for(cls, prior) -> tuple[str, ...]:
        """The optional terms model selection may add with these datasheet values."""
        return tuple(t for t in cls.fit_terms if t not in cls.base_terms and
                     (t not in cls.metric_terms or bool(getattr(prior, "has_scale", False))))

    @classmethod
    def term_names(cls, term: str, fixed: set[str]) -> tuple[str, ...]:
        """The θ entries (or extras) ``term`` frees when the entries ``fixed`` are held."""
        return cls.fit_terms[term]

    @classmethod
    def prior_theta(cls, prior) -> dict[str, tuple[float, str]]:
        """θ entries a datasheet fixes: name -> (value, why, for the result's message)."""
        return {}

    @classmethod
    def fit_template(cls, scale: float = 1.0) -> Any:
        """A model of the family at the fit's size ``scale`` (neutral values) that the solver moves
        with ``with_theta``."""
        raise NotImplementedError(f"{cls.__name__} is not calibrated by panocal")

    @classmethod
    def start_thetas(cls, c0: tuple[float, float], gamma0: float, rim_px: float | None,
                     xi_starts: tuple[float, ...]) -> list[dict[str, float]]:
        """The solver's starts without a previous model, as θ entries: from the image centre ``c0``
        (px), the line-image estimate of the unified focal length ``gamma0`` (px, Mei's at ξ = 1) and
        the rim circle's image radius (px, or None); ``xi_starts`` for a family with a free ξ."""
        raise NotImplementedError(f"{cls.__name__} is not calibrated by panocal")

    def unified_theta(self) -> dict[str, float] | None:
        """The model in the unified parameters other families start from (ξ, γ, cx, cy, distortion
        k1..p2 on the unified plane, tilt_x, tilt_y), or None where it has none."""
        return None

    @classmethod
    def theta_from_unified(cls, u: dict[str, float]) -> dict[str, float] | None:
        """θ entries of this family from unified parameters (:meth:`unified_theta` of another
        model), or None where the family cannot start from them."""
        return None

    def start_theta(self, family: type) -> dict[str, float] | None:
        """θ entries that start ``family``'s fit from this model: its own θ for its own family, else
        through the unified parameters; None where there is no such start."""
        if type(self) is family:
            return self.fitted_values()
        u = self.unified_theta()
        return None if u is None else family.theta_from_unified(u)

    def fitted_values(self) -> dict[str, float]:
        """Every value a fit of the family may free (θ entries and extras), by name."""
        out = dict(zip(self.theta_names, (float(v) for v in self.theta)))  # type: ignore[attr-defined]
        out.update(self.extras())
        return out

    def with_extras(self, values: dict[str, float]) -> Any:
        """The model with its :attr:`extra_names` set from ``values``."""
        return self

    def extras(self) -> dict[str, float]:
        """The model's :attr:`extra_names`, by name."""
        return {}

    def fitted_terms(self) -> tuple[str, ...]:
        """The optional terms this model has (nonzero), for refitting it as it is."""
        return ()

    # ---- what the numbers mean ----------------------------------------------------------------
    @classmethod
    def has_prior_scale(cls, prior) -> bool:
        """Whether ``prior`` gives this family's size."""
        return False

    @property
    def scale_length(self) -> float:
        """The length that fixes the family's size (a hyperbola's b, a paraboloid's h); 1 without a size."""
        return 1.0

    def scale_from_prior(self, prior, rim_px: float | None) -> float | None:
        """The family's size (:attr:`scale_length`, metres) from the datasheet values ``prior`` and the
        rim circle's image radius (px); None where the prior needs the rim circle and it is unknown."""
        return 1.0

    def at_scale(self, scale: float, rim_px: float | None, hole_px: float | None, *,
                 rescale_extras: bool = True) -> Any:
        """The model at the size ``scale`` (its :attr:`scale_length`), with the image limits of the rim
        and hole circles (px, or None); lengths among the extras are rescaled unless
        ``rescale_extras`` is False (they were fitted at that size already)."""
        return self

    def relative_note(self) -> str:
        """What the lengths are relative to, when no datasheet value fixes the size."""
        return "lengths are relative"

    def derived_numbers(self, values: dict[str, float], scale: float, absolute: bool) -> dict[str, float]:
        """The family's derived numbers (a hyperbola's f, b/a, a, b, e) as functions of the fitted
        values ``values`` (θ entries by name) at the size ``scale``; their 1-sigmas are propagated
        from the fit's covariance by differences of this function."""
        return {}

    #: what the physical numbers assume that the images cannot check, in one sentence ("" for nothing)
    assumption_note: ClassVar[str] = ""

    def assumed_covariance(self, values: dict[str, float], names: list[str], terms: tuple[str, ...]) -> NDArray | None:
        """What the physical numbers assume and the images cannot see (a hyperbola's lens at the second
        focus), as a (P, P) covariance over the fitted ``names`` (the order of the fit's covariance),
        given the fitted ``values`` and the fit's optional ``terms``; None for nothing. It widens the
        ranges of the derived numbers only, never the model's covariance: the images fix the
        projection, and the assumption is in what its numbers mean (docs/maths.md §12)."""
        return None

    #: fitted names whose 1-sigma the derived values replace in the result
    replaced_by_derived: ClassVar[tuple[str, ...]] = ()

    def theta_sigmas(self, sigma: dict[str, float]) -> dict[str, float]:
        """The 1-sigma of θ entries from a calibration file's 1-sigmas (the family's fixed entries
        left out): what a consumer that perturbs θ (the map's uncertainty) takes."""
        return {n: float(sigma[n]) for n in self.theta_names if n in sigma and n not in self.fixed_theta}

    def summary(self, sigma: dict[str, float]) -> str:
        """The fitted numbers in one clause, for the result's message."""
        return f"{self.name}"  # type: ignore[attr-defined]

    def physical_problems(self) -> list[str]:
        """Why the numbers describe no real device (empty when they do)."""
        return []

    def datasheet_prior(self, relative: bool, fixed: dict[str, str]) -> dict[str, float]:
        """The datasheet values (as :class:`~panocal.calibration.fit.MirrorPrior` keywords) that
        make a refit of the calibration's views this calibration's (its size, its shape when the
        datasheet fixed it; ``fixed`` is the result's held-fixed notes)."""
        return {}

    # ---- the report ----------------------------------------------------------------------------
    def report_values(self) -> dict[str, float | None]:
        """Every number the report's parameter table shows, by name (None where an option is unset)."""
        return {n: float(getattr(self, n)) for n in self.report_doc if isinstance(getattr(self, n, None), float)}

    def report_unit(self, name: str, unit: str, relative: bool) -> str:
        """The unit printed for ``name`` (a length at a relative scale in :attr:`relative_unit`)."""
        return self.relative_unit if relative and unit == "m" else unit

    def report_status(self, name: str, sigma: float | None, relative: bool, rim_given: bool) -> str | None:
        """The parameter table's status of ``name`` where the family says more than "fitted" or
        "derived" (None: the generic rule)."""
        return None

    def scale_paragraph(self, note: str) -> str:
        """The report's paragraph (plain text) on what the images determine and how the size was fixed."""
        return f"Scale: {note}."


def calibratable_families(models: dict[str, type]) -> tuple[type, ...]:
    """The families of ``models`` (the registry) that ``panocal calibrate`` fits, in the order model
    selection tries them."""
    return tuple(sorted((m for m in models.values() if getattr(m, "calibratable", False)),
                        key=lambda m: (m.selection_rank, m.name)))


def numeric_gradient(fn, x: NDArray, rel: float = 1e-7) -> NDArray:
    """(K, P) central differences of ``fn``: (P,) -> (K,) at ``x`` (a one-sided difference where the
    function is undefined on one side, as ξ next to 1)."""
    x = np.asarray(x, dtype=float)
    base = np.asarray(fn(x), dtype=float)
    J = np.zeros((len(base), len(x)))
    for j in range(len(x)):
        h = rel * max(abs(x[j]), 1e-3)
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        try:
            fp = np.asarray(fn(xp), dtype=float)
        except ValueError:
            fp = None
        try:
            fm = np.asarray(fn(xm), dtype=float)
        except ValueError:
            fm = None
        if fp is not None and fm is not None:
            J[:, j] = (fp - fm) / (2 * h)
        elif fp is not None:
            J[:, j] = (fp - base) / h
        elif fm is not None:
            J[:, j] = (base - fm) / h
        else:
            J[:, j] = math.nan
    return J
