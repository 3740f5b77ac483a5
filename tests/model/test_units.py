"""Unit spellings TruckSim and users write, converted to SI; an unknown unit is an error."""

from __future__ import annotations

import numpy as np
import pytest

from model.errors import RunFormatError
from model.units import G0, SI_UNITS, known_units, si_factor, to_si


@pytest.mark.parametrize(("unit", "quantity", "factor"), [
    ("km/h", "speed", 1 / 3.6), ("m/s", "speed", 1.0), ("mph", "speed", 0.44704),
    ("g", "acceleration", 9.80665), ("m/s2", "acceleration", 1.0), ("m/s^2", "acceleration", 1.0),
    ("N", "force", 1.0), ("kN", "force", 1e3),
    ("MPa", "pressure", 1.0), ("kPa", "pressure", 1e-3), ("bar", "pressure", 0.1),
    ("psi", "pressure", 6.894757293168361e-3),
    ("m", "length", 1.0), ("km", "length", 1e3),
    ("s", "time", 1.0), ("ms", "time", 1e-3),
    ("deg", "angle", np.pi / 180), ("rad", "angle", 1.0),
])
def test_what_trucksim_and_users_write(unit, quantity, factor):
    assert si_factor(unit, quantity) == pytest.approx(factor, rel=1e-15)
    assert si_factor(SI_UNITS[quantity], quantity) == 1.0


def test_hand_converted_values():
    # 100 psi, FMVSS 121's application pressure, is 0.6895 MPa; 60 mph is 96.56 km/h = 26.82 m/s
    assert float(to_si(100.0, "psi", "pressure")) == pytest.approx(0.6894757, abs=1e-7)
    assert float(to_si(60.0, "mph", "speed")) == pytest.approx(96.56064 / 3.6, rel=1e-12)
    np.testing.assert_allclose(to_si(np.array([-0.5, 1.0]), "g", "acceleration"), [-0.5 * G0, G0])


def test_spacing_and_case_where_they_are_harmless():
    assert si_factor(" k N ", "force") == 1e3
    assert si_factor("KN", "force") == si_factor("kn", "force") == 1e3
    assert si_factor("KPA", "pressure") == 1e-3
    assert si_factor("KM/H", "speed") == pytest.approx(1 / 3.6)
    assert si_factor("M", "length") == 1.0


def test_capital_g_is_not_an_acceleration():
    with pytest.raises(RunFormatError, match="unknown acceleration unit 'G'"):
        si_factor("G", "acceleration")


def test_unknown_unit_names_the_file_and_channel_and_lists_the_known_ones():
    with pytest.raises(RunFormatError) as info:
        si_factor("furlong/fortnight", "speed", source="r.erd", channel="Vx")
    err = info.value
    assert err.source == "r.erd" and err.location == "channel 'Vx'"
    assert "unknown speed unit 'furlong/fortnight'" in str(err)
    assert all(u in str(err) for u in known_units("speed"))
    with pytest.raises(ValueError, match="unknown quantity"):
        si_factor("m", "volume")


@pytest.mark.parametrize("quantity", sorted(set(SI_UNITS) - {"acceleration"}))
def test_every_spelling_of_a_case_insensitive_quantity_is_accepted_in_capitals(quantity):
    for unit in known_units(quantity):
        assert si_factor(unit.upper(), quantity) == si_factor(unit, quantity), unit
