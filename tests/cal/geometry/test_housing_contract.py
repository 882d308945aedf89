"""The contract every registered housing kind keeps (`bubblebox_cal.geometry.housings.HOUSINGS`): a new kind
added to the registry is checked here without touching this file."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bubblebox_cal.geometry.housings import HOUSINGS, Housing, HousingError, housing_class, housing_from_dict

KINDS = sorted(HOUSINGS)


def _dirs(n=200, half_angle_deg=30.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.radians(half_angle_deg) * np.sqrt(rng.random(n))
    p = rng.uniform(0, 2 * np.pi, n)
    return np.c_[np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)]


def _points(h, n=200, seed=0):
    """Points in the outer medium at 0.1-0.4 m along traced rays, and the inside directions that reach them."""
    d = _dirs(n, seed=seed)
    o, v, ok = h.trace_out(d)
    assert ok.all()
    s = np.random.default_rng(seed + 1).uniform(0.1, 0.4, n)
    return o + s[:, None] * v, d


@pytest.mark.parametrize("kind", KINDS)
def test_registered_class_implements_the_protocol(kind):
    h = HOUSINGS[kind].example()
    assert isinstance(h, Housing) and h.kind == kind and housing_class(kind) is HOUSINGS[kind]
    assert set(h.default_free_params) <= set(h.param_names)
    assert np.isfinite(h.paraxial_magnification()) and h.paraxial_magnification() > 0
    assert isinstance(h.describe(), str) and h.describe()


@pytest.mark.parametrize("kind", KINDS)
def test_projection_round_trip(kind):
    h = HOUSINGS[kind].example()
    P, d = _points(h)
    back, ok = h.solve_in(P)
    assert ok.all()
    # |back - d| is the angle between the unit vectors (rad) to first order; arccos is blind below ~1e-8
    assert np.linalg.norm(back - d, axis=1).max() < 1e-9


@pytest.mark.parametrize("kind", KINDS)
def test_point_jacobian_against_finite_differences(kind):
    h = HOUSINGS[kind].example()
    P, _ = _points(h, n=40)
    dirs, ok, J_P, _ = h.solve_in_jacobian(P)
    assert ok.all()
    eps = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = eps
        fd = (h.solve_in(P + e)[0] - h.solve_in(P - e)[0]) / (2 * eps)
        assert np.allclose(J_P[:, :, k], fd, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("kind", KINDS)
def test_parameter_jacobian_against_finite_differences(kind):
    h = HOUSINGS[kind].example()
    P, _ = _points(h, n=40)
    _, ok, _, J_h = h.solve_in_jacobian(P)
    assert ok.all() and J_h.shape == (len(P), 3, len(h.param_names))
    for k, name in enumerate(h.param_names):
        step = 1e-7 if name.startswith(("normal", "centre")) else 1e-8
        e = np.zeros(len(h.param_names))
        e[k] = step
        fd = (h.apply_update(e).solve_in(P)[0] - h.apply_update(-e).solve_in(P)[0]) / (2 * step)
        assert np.allclose(J_h[:, :, k], fd, rtol=1e-4, atol=1e-6), name


@pytest.mark.parametrize("kind", KINDS)
def test_serialization_round_trip(kind):
    h = HOUSINGS[kind].example()
    d = json.loads(json.dumps(h.to_dict()))
    assert d["kind"] == kind
    back = housing_from_dict(d, source="t.json: housing")
    assert back == h and back.to_dict() == h.to_dict()
    water = h.with_outer_index(1.3445)
    assert water.outer_index == pytest.approx(1.3445) and water.kind == kind


def test_unknown_kind_is_refused_naming_the_field():
    with pytest.raises(HousingError, match=r"cam\.json: housing\.kind is 'cylinder'; expected one of 'flat'"):
        housing_from_dict({"kind": "cylinder"}, source="cam.json: housing")
