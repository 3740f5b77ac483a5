"""Thesis Eq. 1-4 against values worked out by hand from Table 1."""

from __future__ import annotations

import math

import numpy as np
import pytest

from model.load_transfer import (
    hitch_fz_N,
    load_transfer_N,
    static_hitch_fz_N,
    trailer_accel_mps2,
    trailer_axle_fx_N,
    trailer_axle_fz_N,
    trailer_longitudinal_balance,
    trailer_resistance_N,
    trailer_wheel_fz_N,
)
from model.units import G0
from model.vehicle import TABLE1

# Table 1: m2 28 730 kg, B2 5.221 m, C2 4.779 m (B2 + C2 = 10 m), H2 - H1 = 1.935 - 1.100 = 0.835 m.
M2G = 28730 * 9.80665  # 281 745.05 N


def test_static_hitch_load_is_table1_value():
    # m2 g B2 / (B2 + C2) = 281 745.05 * 0.5221 = 147 099.1 N: the thesis's 147.1 kN.
    fz = hitch_fz_N(TABLE1, 0.0)
    assert fz == pytest.approx(147_099.09, abs=0.05)
    assert round(float(fz) / 1e3, 1) == 147.1
    assert TABLE1.static_hitch_fz_N == pytest.approx(float(fz), rel=1e-12)


def test_static_trailer_axle_load_is_table1_value():
    # m2 g C2 / (B2 + C2) = 281 745.05 * 0.4779 = 134 646.0 N with standard gravity; the thesis's
    # 134.7 kN is the same with g = 9.81 (134 691.7 N), so allow its rounding.
    axle = trailer_axle_fz_N(TABLE1, 0.0)
    assert axle == pytest.approx(134_645.96, abs=0.05)
    assert abs(float(axle) - 134.7e3) < 0.1e3
    assert float(trailer_wheel_fz_N(TABLE1, 0.0)) == pytest.approx(0.5 * float(axle), rel=1e-15)
    assert float(axle) + float(hitch_fz_N(TABLE1, 0.0)) == pytest.approx(M2G, rel=1e-12)


def test_braking_moves_load_onto_the_hitch():
    # Eq. 1: dW = m2 (H2 - H1) K2 / (B2 + C2) a_x2. Braking is a_x2 < 0, so dW < 0, and Eq. 2
    # subtracts dW: F_zh rises by |dW| and the trailer axle (Eq. 3, + dW/2 per wheel) unloads.
    # a_x2 = -5 m/s^2, K2 = 0.95: 28 730 * 0.835 * 0.95 / 10 * 5 = 11 395.04 N onto the hitch.
    dw = load_transfer_N(TABLE1, -5.0)
    assert dw == pytest.approx(-11_395.04, abs=0.01)
    static = hitch_fz_N(TABLE1, 0.0)
    assert hitch_fz_N(TABLE1, -5.0) - static == pytest.approx(11_395.04, abs=0.01)
    assert trailer_axle_fz_N(TABLE1, -5.0) - trailer_axle_fz_N(TABLE1, 0.0) == pytest.approx(
        -11_395.04, abs=0.01)
    # and accelerating moves it back onto the trailer axle
    assert hitch_fz_N(TABLE1, 1.0) < static


def test_k2_none_is_the_vehicles_and_scales_linearly():
    a = np.linspace(-6.0, 1.0, 8)
    np.testing.assert_allclose(load_transfer_N(TABLE1, a), load_transfer_N(TABLE1, a, K2=0.95))
    np.testing.assert_allclose(load_transfer_N(TABLE1, a, K2=1.9),
                               2.0 * load_transfer_N(TABLE1, a, K2=0.95), rtol=1e-14)
    assert np.all(load_transfer_N(TABLE1, a, K2=0.0) == 0.0)


def test_value_on_a_grade():
    # 4 deg uphill, at rest: 28 174.51 * (5.221 cos 4deg - 0.835 sin 4deg) = 145 099.70 N;
    # per trailer wheel 14 087.25 * (4.779 cos 4deg + 0.835 sin 4deg) = 67 979.52 N.
    phi = math.radians(4.0)
    assert float(static_hitch_fz_N(TABLE1, phi)) == pytest.approx(145_099.70, abs=0.01)
    assert float(trailer_wheel_fz_N(TABLE1, 0.0, phi)) == pytest.approx(67_979.52, abs=0.01)


@pytest.mark.parametrize("grade_deg", [-6.0, 0.0, 3.0, 8.0])
def test_vertical_equilibrium_on_a_grade(grade_deg):
    # With the corrected + sin in Eq. 3: F_zh + 2 F_z3 = m2 g cos(phi), whatever a_x2 and K2.
    phi = math.radians(grade_deg)
    a = np.linspace(-6.5, 2.0, 12)
    vehicle = TABLE1.with_semitrailer_mass(18_730.0)
    for k2 in (0.0, 0.95, 2.3):
        total = hitch_fz_N(vehicle, a, phi, K2=k2) + 2.0 * trailer_wheel_fz_N(vehicle, a, phi, K2=k2)
        np.testing.assert_allclose(total, 18_730.0 * G0 * math.cos(phi), rtol=1e-13)


def test_thesis_sign_would_break_equilibrium_on_a_grade():
    # The printed "- (H2 - H1) sin" in Eq. 3 puts each wheel m2 g (H2 - H1) sin(phi) / L too low.
    phi = math.radians(5.0)
    printed = (M2G / 20.0 * (4.779 * math.cos(phi) - 0.835 * math.sin(phi)))
    ours = float(trailer_wheel_fz_N(TABLE1, 0.0, phi))
    assert ours - printed == pytest.approx(M2G / 10.0 * 0.835 * math.sin(phi), rel=1e-12)


def test_k2_particle_axis_broadcasts_in_front():
    a = np.linspace(-5.0, 0.0, 7)
    k2 = np.array([0.5, 0.95, 1.4])
    fz = hitch_fz_N(TABLE1, a, math.radians(2.0), K2=k2)
    assert fz.shape == (3, 7)
    for i, k in enumerate(k2):
        np.testing.assert_allclose(fz[i], hitch_fz_N(TABLE1, a, math.radians(2.0), K2=float(k)),
                                   rtol=1e-15)
    # a grade per sample broadcasts with a_x2
    grades = np.radians(np.linspace(0.0, 6.0, 7))
    fz = hitch_fz_N(TABLE1, a, grades, K2=k2)
    assert fz.shape == (3, 7)
    np.testing.assert_allclose(fz[1, -1], static_hitch_fz_N(TABLE1, grades[-1]), rtol=1e-15)


def test_longitudinal_balance_eq4():
    # Braking at -5 m/s^2, hitch pushing back with -50 kN, at 25 m/s:
    # drag 0.5 * 1.2 * 0.29 * 4.2 * 25^2 = 456.75 N;
    # 2 F_x3 = m2 a - F_xh + F_d2 = -143 650 + 50 000 + 456.75 = -93 193.25 N (the trailer brakes).
    drag = trailer_resistance_N(TABLE1, 25.0)
    assert float(drag) == pytest.approx(456.75, abs=1e-9)
    axle = trailer_axle_fx_N(TABLE1, -5.0, -50e3, resistance_N=drag)
    assert float(axle) == pytest.approx(-93_193.25, abs=1e-6)
    assert float(trailer_longitudinal_balance(TABLE1, -5.0, -50e3, axle, resistance_N=drag)) == \
        pytest.approx(0.0, abs=1e-8)
    # a deficit of 1 kN in the axle force leaves 1 kN of unbalanced inertia
    assert float(trailer_longitudinal_balance(TABLE1, -5.0, -50e3, axle + 1e3,
                                              resistance_N=drag)) == pytest.approx(-1e3, abs=1e-6)
    assert float(trailer_accel_mps2(TABLE1, -50e3, axle, resistance_N=drag)) == pytest.approx(-5.0)


def test_longitudinal_balance_on_a_grade_is_vectorised():
    phi = math.radians(3.0)
    a = np.linspace(-6.0, 0.5, 9)
    fx = np.linspace(-120e3, 5e3, 9)
    v = np.linspace(28.0, 0.0, 9)
    res = trailer_resistance_N(TABLE1, v, trailer_axle_fz_N(TABLE1, a, phi))
    assert np.all(res >= 0.0)
    axle = trailer_axle_fx_N(TABLE1, a, fx, resistance_N=res, grade_rad=phi)
    np.testing.assert_allclose(
        trailer_longitudinal_balance(TABLE1, a, fx, axle, resistance_N=res, grade_rad=phi),
        0.0, atol=1e-8)
    np.testing.assert_allclose(
        trailer_accel_mps2(TABLE1, fx, axle, resistance_N=res, grade_rad=phi), a, atol=1e-12)
    # uphill, holding still with no hitch force, the axle must push m2 g sin(phi) uphill
    hold = trailer_axle_fx_N(TABLE1, 0.0, 0.0, grade_rad=phi)
    assert float(hold) == pytest.approx(M2G * math.sin(phi), rel=1e-12)
