"""The one ENU <-> NED boundary: conversions are exact, involutive, and agree with MAVLink's conventions."""

import numpy as np

from offboard.kernel import frames


def test_enu_ned_axes():
    east, north, up = np.eye(3)
    assert np.allclose(frames.enu_to_ned(east), [0, 1, 0])   # east is NED's y
    assert np.allclose(frames.enu_to_ned(north), [1, 0, 0])  # north is NED's x
    assert np.allclose(frames.enu_to_ned(up), [0, 0, -1])    # up is minus down


def test_conversion_is_its_own_inverse_and_vectorised(rng):
    v = rng.normal(size=(50, 3))
    assert np.allclose(frames.ned_to_enu(frames.enu_to_ned(v)), v)
    assert np.allclose(frames.enu_to_ned(v)[7], frames.enu_to_ned(v[7]))
    assert np.allclose(np.linalg.norm(frames.enu_to_ned(v), axis=1), np.linalg.norm(v, axis=1))


def test_yaw_and_body_frames():
    # ENU heading 0 (facing East) is NED yaw +90 deg; facing North is NED yaw 0
    assert np.isclose(frames.yaw_enu_to_ned(0.0), np.pi / 2)
    assert np.isclose(frames.yaw_enu_to_ned(np.pi / 2), 0.0)
    q = frames.quaternion_from_yaw_ned(np.pi / 2)  # nose East
    assert np.allclose(frames.frd_to_ned([1, 0, 0], q), [0, 1, 0])  # forward is East
    assert np.allclose(frames.frd_to_ned([0, 1, 0], q), [-1, 0, 0])  # right is South
    assert np.allclose(frames.frd_to_ned([0, 0, 1], q), [0, 0, 1])  # down is down


def test_body_round_trip(rng):
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        v = rng.normal(size=3)
        assert np.allclose(frames.frd_to_ned(frames.ned_to_frd(v, q), q), v)
        assert np.allclose(frames.quaternion_to_matrix(q) @ frames.quaternion_to_matrix(q).T, np.eye(3))


def test_slung_state_round_trip(rng):
    z = rng.normal(size=12)
    load, vehicle = frames.bodies(z)
    assert np.allclose(frames.slung_state(load, vehicle), z)
    pos_ned, vel_ned = load.to_ned()
    back = frames.BodyState.from_ned(pos_ned, vel_ned)
    assert np.allclose(back.position_m, load.position_m) and np.allclose(back.velocity_m_s, load.velocity_m_s)
