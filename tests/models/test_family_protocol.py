"""Each family's knowledge lives in its model class (issue 23, item 2).

The fitter, the model selection, the report, the calibration file, the exports and every other
consumer ask a family (:class:`panocal.models.family.CalibrationFamily`) instead of testing its
name: adding a family touches its own module and its tests. This reads the library with ``ast``
and fails on a family's name compared, matched or looked up, or its class tested with
``isinstance``, outside the family's own module; and it checks that every calibratable family
answers the protocol.
"""

import ast
import math
from pathlib import Path

import numpy as np
import pytest

from panocal.calibration.fit import FAMILIES, FitOptions, MirrorPrior
from panocal.models import MODELS, calibratable_families

ROOT = Path(__file__).resolve().parents[2]
#: the library, but for the synthetic world (panocal/synth), which draws cameras of named families: it
#: is their test data, not one of their consumers
LIBRARY = [p for d in ("panocal", "calibration", "rigs", "capture") for p in sorted((ROOT / d).rglob("*.py"))
           if "synth" not in p.relative_to(ROOT).parts]
FAMILY_CLASSES = {cls.__name__: cls.name for cls in calibratable_families(MODELS)}
NAMES = set(FAMILY_CLASSES.values())


def _own_module(path: Path, family: str) -> bool:
    cls = MODELS[family]
    return path.resolve() == Path(__import__(cls.__module__, fromlist=["_"]).__file__).resolve()


def _names_in(node) -> set[str]:
    """Family names among the string constants of ``node`` (a constant, or a tuple/list/set of them)."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return {node.value} & NAMES
    if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
        return set().union(*(_names_in(e) for e in node.elts)) if node.elts else set()
    return set()


def _violations(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    out = []

    def flag(node, what, names):
        for n in names:
            if not _own_module(path, n):
                out.append(f"{path.relative_to(ROOT)}:{node.lineno}: {what} {n!r}")

    for node in ast.walk(tree):
        if isinstance(node, ast.Compare):
            for operand in (node.left, *node.comparators):
                flag(node, "family name compared:", _names_in(operand))
        elif isinstance(node, ast.match_case):
            pat = node.pattern
            if isinstance(pat, ast.MatchValue):
                flag(node.pattern, "family name matched:", _names_in(pat.value))
        elif isinstance(node, ast.Dict):
            for k in node.keys:
                if k is not None:
                    flag(k, "a table keyed by family name:", _names_in(k))
        elif isinstance(node, ast.Subscript):
            flag(node, "looked up by family name:", _names_in(node.slice))
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("isinstance",
                                                                                                   "issubclass"):
            if len(node.args) == 2:
                arg = node.args[1]
                elts = arg.elts if isinstance(arg, ast.Tuple) else [arg]
                for e in elts:
                    name = e.id if isinstance(e, ast.Name) else e.attr if isinstance(e, ast.Attribute) else None
                    if name in FAMILY_CLASSES:
                        flag(node, "family class tested:", {FAMILY_CLASSES[name]})
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "get" \
                and node.args:
            flag(node, "looked up by family name:", _names_in(node.args[0]))
    return out


def test_the_check_finds_what_it_looks_for(tmp_path):
    """The checker flags each form (it would pass vacuously otherwise)."""
    bad = tmp_path / "bad.py"
    bad.write_text('if m.name == "hyperbolic": pass\n'
                   'x = {"paraboloid": 1}\n'
                   'y = table["unified"]\n'
                   'z = isinstance(m, HyperbolicCamera)\n'
                   'w = family in ("kannala_brandt", "unified")\n'
                   'v = d.get("paraboloid")\n')
    global ROOT
    saved, ROOT = ROOT, tmp_path
    try:
        found = _violations(bad)
    finally:
        ROOT = saved
    assert len(found) == 7, found


def test_no_family_is_named_outside_its_module():
    assert len(LIBRARY) > 100 and NAMES >= {"hyperbolic", "paraboloid", "unified", "kannala_brandt"}
    found = [v for p in LIBRARY for v in _violations(p)]
    assert not found, "\n".join(found)


# ---------------------------------------------------------------------------------------------
# every calibratable family answers the protocol
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", FAMILIES)
def test_every_family_answers_what_the_calibration_asks(name):
    fam = MODELS[name]
    assert fam.calibratable and fam.phrase and fam.report_doc
    t = fam.fit_template(1.0)
    assert isinstance(t, fam) and len(t.theta) == len(fam.theta_names)
    assert set(fam.base_theta) <= set(fam.theta_names) and set(fam.fixed_theta) <= set(fam.theta_names)
    for term, names in fam.fit_terms.items():
        assert names and set(names) <= set(fam.theta_names) | set(fam.extra_names), (term, names)
        FitOptions().with_terms(name, (term,) if term != "tangential" else ("radial", "tangential"))
    for n, (lo, hi) in fam.theta_bounds.items():
        assert n in fam.theta_names and lo < hi
    starts = fam.start_thetas((640.0, 480.0), 400.0, 450.0, (0.9, 0.5))
    assert starts and all(set(s) <= set(fam.theta_names) for s in starts)
    # the gradients the solver calls
    p = np.array([[0.3, -0.2, -0.5], [0.1, 0.4, -0.2]])
    q, dq_dp, dq_dt = t.with_theta(t.theta).project_with_gradients(p, check=False)
    assert q.shape == (2, 2) and dq_dp.shape == (2, 2, 3) and dq_dt.shape == (2, 2, len(fam.theta_names))
    # its numbers, summary and report, at a relative scale
    assert isinstance(t.summary({}), str) and isinstance(t.relative_note(), str)
    assert isinstance(t.report_values(), dict)
    final = t.at_scale(1.0, 450.0, 20.0)
    assert isinstance(final, fam)
    assert fam.tried_with(MirrorPrior()) is True
    # the solver never leaves the family's domain through its bounds
    lo = {n: b[0] for n, b in fam.theta_bounds.items() if math.isfinite(b[0])}
    if lo:
        theta = dict(zip(fam.theta_names, t.theta))
        theta.update({n: v + 1e-9 * max(1.0, abs(v)) for n, v in lo.items()})
        t.with_theta(np.array([theta[n] for n in fam.theta_names]))


def test_the_generic_family_comes_last_and_claims_no_device():
    fams = calibratable_families(MODELS)
    assert fams[-1].claims_device is False and all(f.claims_device for f in fams[:-1])
    assert FAMILIES == tuple(f.name for f in fams)


def test_a_non_central_model_starts_the_next_fit_too():
    """A hyperbola with a lens offset has no chain (no theta), but it starts its own family's refit
    (the offsets kept) and the unified families' (the wizard's rig flow refits such a model)."""
    from panocal.models import HyperbolicCamera, UnifiedCamera

    m = HyperbolicCamera(a=0.015, b=0.0125, f=900.0, cx=640.0, cy=640.0, distortion=(0.01, 0.0, 0.0, 0.0),
                         misalignment=(0.001, -0.002, 1e-4, -2e-4, 3e-4))
    own = m.start_theta(HyperbolicCamera)
    assert own["offset_z"] == pytest.approx(3e-4) and own["tilt_x"] == pytest.approx(0.001)
    u = m.start_theta(UnifiedCamera)
    assert u["xi"] == pytest.approx(m.to_unified()[0]) and u["tilt_x"] == 0.0
    assert u["k1"] == pytest.approx(0.01 * (1 - m.to_unified()[0] ** 2))
