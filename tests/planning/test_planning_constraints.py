"""TSRs, TSR chains and the closed chain: known distances, projection onto them, Jacobians."""

from __future__ import annotations

import numpy as np
import pytest

from geometry import Transform
from planning.constraints import TSR, ClosedChainConstraint, ConstraintSet, TSRChain, TSRConstraint
from planning.errors import InputError
from planning.robots import load_robot


def test_tsr_error_known_answer():
    Tw = Transform.from_euler("z", 30, [0.5, 0.2, 0.1], degrees=True)
    b = np.zeros((6, 2))
    b[0] = (0.0, 0.1)  # slide 10 cm along w's x
    b[5] = (0.0, np.pi / 4)  # yaw up to 45 deg
    tsr = TSR(Tw, Transform.identity(), b)
    inside = Tw @ Transform.from_euler("z", 20, [0.05, 0.0, 0.0], degrees=True)
    assert tsr.error(inside) == pytest.approx((0.0, 0.0), abs=1e-12)
    # 0.3 along x (0.2 beyond the bound) and 60 deg of yaw (15 deg beyond).
    outside = Tw @ Transform.from_euler("z", 60, [0.3, 0.0, 0.0], degrees=True)
    em, er = tsr.error(outside)
    assert er == pytest.approx(np.deg2rad(15), abs=1e-9)
    # Nearest pose: x = 0.1, yaw = 45 deg; the hand sits 0.2 along w's x from it, seen in the nearest frame.
    assert em == pytest.approx(0.2, abs=1e-9)
    with pytest.raises(InputError):
        TSR(Tw, Transform.identity(), np.zeros((5, 2)))
    with pytest.raises(InputError):
        TSR(Tw, Transform.identity(), np.array([[1.0, 0.0]] * 6))


def test_tsr_chain_hinge_then_slide():
    # A door: hinge yaw in [0, 90 deg] at the origin, then a handle 0.5 m out that slides 0.1 m along z.
    b1 = np.zeros((6, 2))
    b1[5] = (0.0, np.pi / 2)
    b2 = np.zeros((6, 2))
    b2[2] = (0.0, 0.1)
    chain = TSRChain(((Transform.identity(), b1), (Transform.from_translation([0.5, 0.0, 0.0]), b2)))
    on = Transform.from_euler("z", 40, degrees=True) @ Transform.from_translation([0.5, 0.0, 0.05])
    assert chain.error(on)[0] == pytest.approx(0.0, abs=1e-6)
    off = Transform.from_euler("z", 40, degrees=True) @ Transform.from_translation([0.5, 0.0, 0.3])
    assert chain.error(off)[0] == pytest.approx(0.2, abs=1e-5)
    single = TSRChain.single(TSR(Transform.identity(), Transform.identity(), b1))
    assert single.error(Transform.from_euler("z", 100, degrees=True))[1] == pytest.approx(np.deg2rad(10), abs=1e-9)


def test_projection_onto_tsr_and_jacobian():
    r = load_robot("panda")
    rng = np.random.default_rng(4)
    T = r.fk(r.home)
    b = np.zeros((6, 2))
    b[5] = (-0.5, 0.5)
    cs = ConstraintSet(r, [TSRConstraint(TSR(T, Transform.identity(), b))])
    for _ in range(5):
        q0 = r.home + rng.normal(0, 0.1, r.n_joints)
        q = cs.project(q0)
        assert q is not None and cs.satisfied(q, 1e-5, 1e-5) and r.within_limits(q)
    # Jacobian vs finite differences for a point TSR (with free axes the Jacobian is the one of the hand pose
    # error to the current nearest pose: the CBiRRT practice; it ignores how the nearest pose moves with q).
    cs = ConstraintSet(r, [TSRConstraint(TSR(T, Transform.identity(), np.zeros((6, 2))))])
    q = r.home + rng.normal(0, 0.05, r.n_joints)
    J = cs.jacobian(q)
    h = 1e-6
    for j in range(r.n_joints):
        dq = np.zeros(r.n_joints)
        dq[j] = h
        num = (cs.residual(q + dq) - cs.residual(q - dq)) / (2 * h)
        np.testing.assert_allclose(J[:, j], num, atol=1e-4)


def test_closed_chain_projection_and_jacobian():
    r = load_robot("pr2")
    rng = np.random.default_rng(9)
    T_r, T_l = r.fk(r.home, "ugm_tool_r"), r.fk(r.home, "ugm_tool_l")
    cc = ClosedChainConstraint("ugm_tool_r", "ugm_tool_l", T_r.inverse() @ T_l)
    cs = ConstraintSet(r, [cc])
    assert cs.satisfied(r.home, 1e-9, 1e-9)
    q = r.home + rng.normal(0, 0.05, r.n_joints)
    J = cs.jacobian(q)
    h = 1e-6
    for j in range(r.n_joints):
        dq = np.zeros(r.n_joints)
        dq[j] = h
        np.testing.assert_allclose(J[:, j], (cs.residual(q + dq) - cs.residual(q - dq)) / (2 * h), atol=1e-4)
    qp = cs.project(q)
    assert qp is not None
    Tr, Tl = r.fk(qp, "ugm_tool_r"), r.fk(qp, "ugm_tool_l")
    assert (Tr.inverse() @ Tl).almost_equal(T_r.inverse() @ T_l, atol_m=1e-5, atol_rad=1e-5)
