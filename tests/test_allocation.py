import numpy as np
import pytest
from flyinghand.onboard.allocation import Allocator
from flyinghand.shared.rotors import allocation_matrix
from flyinghand.shared.vehicle import GRAVITY


def test_map_is_invertible_and_hover_is_symmetric(params):
    A = allocation_matrix(params.rotors)
    assert np.linalg.cond(A) < 10
    alloc = Allocator(params.rotors).allocate(
        np.array([0, 0, params.total_mass * GRAVITY, 0, 0, 0])
    )
    assert not alloc.saturated
    assert np.allclose(alloc.thrusts, params.hover_thrust_per_rotor)


def test_unsaturated_wrench_is_realised_exactly(params):
    w = np.array([3.0, -2.0, 80.0, 1.0, -1.5, 0.3])
    alloc = Allocator(params.rotors).allocate(w)
    assert not alloc.saturated
    assert np.allclose(alloc.wrench, w)


def test_saturation_stays_in_bounds_and_keeps_lift_and_attitude_first(params):
    r = params.rotors
    # Far more lateral force and yaw than the rotors can give, at hover lift.
    w = np.array([60.0, 0.0, params.total_mass * GRAVITY, 2.0, 0.0, 15.0])
    alloc = Allocator(r).allocate(w)
    assert alloc.saturated
    assert np.all(alloc.thrusts >= r.thrust_min - 1e-9)
    assert np.all(alloc.thrusts <= r.thrust_max + 1e-9)
    err = np.abs(alloc.wrench - w)
    # Lift and roll torque are kept far better than the lateral force and yaw that were cut.
    assert err[2] < 0.05 * w[2]
    assert err[3] < 1.0
    assert err[0] > 5.0


def test_non_finite_wrench_is_refused(params):
    with pytest.raises(ValueError, match="6 finite numbers"):
        Allocator(params.rotors).allocate(np.array([0, 0, np.nan, 0, 0, 0]))
