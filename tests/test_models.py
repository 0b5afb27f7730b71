"""Robot models: descriptions, kinematics, dynamics and effects (physics, not just "it runs")."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

import deformopt
from deformopt.errors import InputError, RobotDescriptionError, UnreachableError
from deformopt.models import EFFECTS
from deformopt.models.description import robots_dir

from conftest import random_configurations


@pytest.fixture(params=deformopt.shipped_robots())
def robot(request):
    """Every shipped robot, the double pendulum too (these model tests are cheap; the suite-wide
    fixture of conftest.py stays at two robots to keep the slower modules' time)."""
    return deformopt.load_robot(request.param)


def _full_robot(robot, rng):
    """The robot with every algebraic effect of the vocabulary switched on (random parameters)."""
    n = robot.dof
    return (
        robot.with_effect("armature", inertia=rng.uniform(0.01, 0.3, n))
        .with_effect("viscous_friction", coefficient=rng.uniform(0.01, 0.5, n))
        .with_effect("coulomb_friction", coefficient=rng.uniform(0.1, 2.0, n))
        .with_effect("stribeck_friction", amplitude=rng.uniform(0.1, 1.0, n), velocity=rng.uniform(0.05, 0.3, n))
        .with_effect("payload", mass=1.3, offset=[0.02, -0.01])
    )


# ---- descriptions -----------------------------------------------------------------------------
def test_shipped_robots_load_with_method_numbers():
    p = deformopt.load_robot("planar3dof")
    assert p.dof == 3 and p.task_names == ("x", "y", "phi")
    np.testing.assert_allclose(p.kinematics.link_lengths, [0.35, 0.30, 0.12])
    np.testing.assert_allclose(p.rigid_body.inertia, p.rigid_body.mass * p.kinematics.link_lengths**2 / 12)
    np.testing.assert_allclose(p.effect("armature").inertia, [0.30, 0.20, 0.05])
    np.testing.assert_allclose(p.limits.torque.max, [40, 25, 8])
    np.testing.assert_allclose(p.gains.kv, 2 * np.sqrt(p.gains.kp), rtol=1e-12)
    s = deformopt.load_robot("scara")
    assert s.dof == 2 and s.limits.torque.type == "speed_dependent"
    assert s.rigid_body.h11 == 37.9687 and s.rigid_body.h22 == 17.2015
    assert deformopt.shipped_robots() == ["double_pendulum", "planar3dof", "scara"]


def test_load_by_path_equals_load_by_name():
    a = deformopt.load_robot("scara")
    b = deformopt.load_robot(robots_dir() / "scara.toml")
    assert a.fingerprint() == b.fingerprint()


def _write(tmp_path, text):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "edit, field",
    [
        (("mass = [2.0, 1.5, 0.6]", "mass = [2.0, -1.5, 0.6]"), "rigid_body.mass"),
        (("mass = [2.0, 1.5, 0.6]", "mass = [2.0, 1.5]"), "rigid_body.mass"),
        (("qd_max = [4.0, 5.0, 6.0]", ""), "limits.qd_max"),
        (("[effects.viscous_friction]", "[effects.viscous_frictoin]"), "viscous_frictoin"),
        (("coefficient = [0.05, 0.05, 0.02]", "coefficient = [0.05, -0.05, 0.02]"), "coefficient"),
        (('elbow = "positive"', 'elbow = "up"'), "kinematics.elbow"),
        (("max = [40.0, 25.0, 8.0]", "max = [40.0, 25.0, nan]"), "limits.torque.max"),
    ],
)
def test_invalid_descriptions_name_file_and_field(tmp_path, edit, field):
    text = (robots_dir() / "planar3dof.toml").read_text()
    assert edit[0] in text
    path = _write(tmp_path, text.replace(edit[0], edit[1]))
    with pytest.raises(RobotDescriptionError) as exc:
        deformopt.load_robot(path)
    assert "bad.toml" in str(exc.value) and field in str(exc.value)


@pytest.mark.parametrize(
    "robot_name, edit, key, suggestion",
    [
        ("scara", ("kp_max = [2500.0, 2500.0]", "kp_mx = [2500.0, 2500.0]"), "control.kp_mx", "kp_max"),
        ("planar3dof", ("gravity = [0.0, -9.81]", "gravty = [0.0, -9.81]\ngravity = [0.0, -9.81]"), "gravty", "gravity"),
        ("planar3dof", ('elbow = "positive"', 'elbow = "positive"\nelbw = "negative"'), "kinematics.elbw", "elbow"),
        ("planar3dof", ("com = [0.175, 0.15, 0.06]", "com = [0.175, 0.15, 0.06]\ninertia_abot = 'com'"), "rigid_body.inertia_abot", "inertia_about"),
        ("scara", ("slope = [984.987, 984.987]", "slpe = [984.987, 984.987]"), "limits.torque.slpe", "slope"),
        ("planar3dof", ("q_min = [-2.9, -2.9, -2.9]", "qmin = [-2.9, -2.9, -2.9]"), "limits.qmin", "q_min"),
        ("planar3dof", ("linf = [2.0, 2.0, 2.0]", "lnf = [2.0, 2.0, 2.0]"), "disturbance.lnf", "linf"),
        ("planar3dof", ("[effects.viscous_friction]", "[effects.viscous_frictoin]"), "effects.viscous_frictoin", "viscous_friction"),
        ("double_pendulum", ("smoothing = [0.01, 0.01]", "smoothng = [0.01, 0.01]"), "effects.coulomb_friction.smoothng", "smoothing"),
    ],
)
def test_unknown_keys_are_errors_suggesting_the_closest_key(tmp_path, robot_name, edit, key, suggestion):
    text = (robots_dir() / f"{robot_name}.toml").read_text()
    assert edit[0] in text
    with pytest.raises(RobotDescriptionError) as exc:
        deformopt.load_robot(_write(tmp_path, text.replace(edit[0], edit[1])))
    msg = str(exc.value)
    assert msg.startswith(f"bad.toml: {key}: unknown") and f"did you mean {suggestion!r}?" in msg, msg


def test_an_unknown_key_far_from_any_lists_the_valid_ones(tmp_path):
    text = (robots_dir() / "scara.toml").read_text().replace("kv = [20.0, 20.0]", "kv = [20.0, 20.0]\nzzz = 1")
    with pytest.raises(RobotDescriptionError, match=r"control\.zzz: unknown key; \(valid: kp, kp_max, kp_min, kv\)"):
        deformopt.load_robot(_write(tmp_path, text))


@pytest.mark.parametrize("name", deformopt.shipped_robots())
def test_every_shipped_robot_loads_and_round_trips(name, tmp_path, rng):
    robot = deformopt.load_robot(name)
    back = deformopt.load_robot(robot.save(tmp_path / f"{name}.toml"))
    assert back.fingerprint() == robot.fingerprint() and back.to_dict() == robot.to_dict()
    q = random_configurations(robot, rng, 20)
    qd = rng.normal(0, 1, q.shape)
    np.testing.assert_array_equal(back.inverse_dynamics(q, qd, qd), robot.inverse_dynamics(q, qd, qd))


def _joint_axis_form(robot):
    """The same links written with inertias about the joint axes (parallel-axis theorem)."""
    d = robot.to_dict()
    rb = robot.rigid_body
    d["rigid_body"]["inertia"] = [float(v) for v in rb.inertia + rb.mass * rb.com**2]
    d["rigid_body"]["inertia_about"] = "joint"
    return deformopt.models.robot_from_dict(d)


def test_inertia_about_joint_and_com_describe_the_same_model(rng):
    com = deformopt.load_robot("planar3dof")
    joint = _joint_axis_form(com)
    assert joint.rigid_body.inertia_about == "joint" and joint.fingerprint() != com.fingerprint()
    q = random_configurations(com, rng, 50)
    qd, qdd = rng.normal(0, 3, q.shape), rng.normal(0, 10, q.shape)
    np.testing.assert_allclose(joint.mass_matrix(q), com.mass_matrix(q), rtol=0, atol=1e-12)
    np.testing.assert_allclose(joint.coriolis(q, qd), com.coriolis(q, qd), rtol=0, atol=1e-12)
    np.testing.assert_allclose(joint.gravity_torque(q), com.gravity_torque(q), rtol=0, atol=1e-12)
    np.testing.assert_allclose(joint.inverse_dynamics(q, qd, qdd), com.inverse_dynamics(q, qd, qdd), rtol=0, atol=1e-12)


def test_com_inertias_must_be_nonnegative_but_joint_axis_ones_only_need_a_definite_mass_matrix(tmp_path):
    text = (robots_dir() / "double_pendulum.toml").read_text()
    assert 'inertia_about = "joint"' in text
    # the identified I2 is below m2 r2^2: as a COM inertia that is negative and refused ...
    dp = deformopt.load_robot("double_pendulum")
    com_text = text.replace('inertia_about = "joint"', 'inertia_about = "com"')
    com_text = com_text.replace("inertia = [0.042111626356002546, 0.05065804846339772]", "inertia = " + str([float(v) for v in dp.rigid_body.com_inertia]))
    with pytest.raises(RobotDescriptionError, match=r"bad\.toml: rigid_body\.inertia: must be >= 0"):
        deformopt.load_robot(_write(tmp_path, com_text))
    # ... while a joint-axis inertia so small that M is indefinite somewhere in the joint range is refused
    bad = text.replace("inertia = [0.042111626356002546, 0.05065804846339772]", "inertia = [0.042111626356002546, 0.001]")
    with pytest.raises(RobotDescriptionError, match=r"bad\.toml: rigid_body: the mass matrix .* not positive definite at q = .*inertia_about = 'joint'"):
        deformopt.load_robot(_write(tmp_path, bad))


def test_optional_keys_at_their_default_are_not_written():
    # descriptions written before inertia_about and Coulomb smoothing existed keep their fingerprints
    planar = deformopt.load_robot("planar3dof")
    assert "inertia_about" not in planar.to_dict()["rigid_body"]
    sharp = planar.with_effect("coulomb_friction", coefficient=0.2)
    assert sharp.to_dict()["effects"]["coulomb_friction"] == {"coefficient": [0.2] * 3}
    smooth = planar.with_effect("coulomb_friction", coefficient=0.2, smoothing=0.01)
    assert smooth.to_dict()["effects"]["coulomb_friction"]["smoothing"] == [0.01] * 3
    assert smooth.fingerprint() != sharp.fingerprint()


def _without_coulomb(robot):
    """The robot without Coulomb friction (the double pendulum ships with it)."""
    return robot.without_effect("coulomb_friction") if robot.has_effect("coulomb_friction") else robot


def test_coulomb_smoothing_is_the_atan_law(robot):
    robot = _without_coulomb(robot)
    r = robot.with_effect("coulomb_friction", coefficient=0.8, smoothing=0.05)
    qd = np.outer([-2.0, -0.05, -1e-3, 0.0, 1e-3, 0.05, 2.0], np.ones(robot.dof))
    expected = 0.8 * (2 / np.pi) * np.arctan(qd / 0.05)
    np.testing.assert_allclose(r.friction(qd) - robot.friction(qd), expected, rtol=1e-12, atol=1e-15)
    # the same law in the optimisers' model; |F| stays below the coefficient (the checker's bound)
    smooth = np.asarray(r.smooth_functions.F(qd.T)).T - np.asarray(robot.smooth_functions.F(qd.T)).T
    np.testing.assert_allclose(smooth, expected, rtol=1e-12, atol=1e-15)
    assert np.all(np.abs(expected) < 0.8)


def test_unknown_robot_and_broken_toml(tmp_path):
    with pytest.raises(RobotDescriptionError, match="shipped robots"):
        deformopt.load_robot("no_such_robot")
    with pytest.raises(RobotDescriptionError, match="not valid TOML"):
        deformopt.load_robot(_write(tmp_path, "name = [unclosed"))


def test_save_round_trip(robot, tmp_path, rng):
    full = _full_robot(robot, rng).with_effect("joint_offset", offset=rng.normal(0, 0.01, robot.dof))
    path = full.save(tmp_path / "fitted.toml")
    back = deformopt.load_robot(path)
    assert back.fingerprint() == full.fingerprint()
    q = random_configurations(robot, rng, 5)
    qd, qdd = rng.normal(size=(2, 5, robot.dof))
    np.testing.assert_allclose(back.inverse_dynamics(q, qd, qdd), full.inverse_dynamics(q, qd, qdd), rtol=1e-13, atol=1e-12)


# ---- dynamics -----------------------------------------------------------------------------------
def test_mass_matrix_symmetric_positive_definite(robot, rng):
    M = _full_robot(robot, rng).mass_matrix(random_configurations(robot, rng, 200, margin=0.0))
    np.testing.assert_allclose(M, M.transpose(0, 2, 1), atol=1e-14)
    assert np.all(np.linalg.eigvalsh(M) > 0)


def test_mdot_minus_2c_is_skew_symmetric(robot, rng):
    full = _full_robot(robot, rng)
    for q in random_configurations(robot, rng, 20):
        qd = rng.normal(size=robot.dof)
        h = 1e-6
        Mdot = (full.mass_matrix(q + h * qd) - full.mass_matrix(q - h * qd)) / (2 * h)
        S = Mdot - 2 * full.coriolis_matrix(q, qd)
        np.testing.assert_allclose(S + S.T, 0, atol=1e-7)
        np.testing.assert_allclose(full.coriolis_matrix(q, qd) @ qd, full.coriolis(q, qd), atol=1e-12)


def test_scara_matches_table_2_1_formulas(rng):
    s = deformopt.load_robot("scara")
    rb = s.rigid_body
    q = random_configurations(s, rng, 50)
    qd = rng.normal(size=(50, 2))
    c2, s2 = np.cos(q[:, 1]), np.sin(q[:, 1])
    M = s.mass_matrix(q)
    np.testing.assert_allclose(M[:, 0, 0], rb.h11 + rb.g11 * c2 + rb.h1 * s2, atol=1e-12)
    np.testing.assert_allclose(M[:, 0, 1], rb.h12 + rb.g12 * c2 + rb.g2 * s2, atol=1e-12)
    np.testing.assert_allclose(M[:, 1, 1], rb.h22, atol=1e-12)
    v1 = (-rb.g11 * s2 + rb.h1 * c2) * qd[:, 0] * qd[:, 1] + (-rb.g12 * s2 + rb.g2 * c2) * qd[:, 1] ** 2
    v2 = (rb.g12 * s2 - rb.g2 * c2) * qd[:, 0] ** 2
    np.testing.assert_allclose(s.coriolis(q, qd), np.column_stack([v1, v2]), atol=1e-12)
    np.testing.assert_allclose(s.gravity_torque(q), 0.0, atol=0)


def test_scara_speed_dependent_torque_limits():
    s = deformopt.load_robot("scara")
    qd = np.array([[0.0, 0.5], [1.0, -1.0], [-0.2, 1.2]])
    lo, hi = s.torque_limits(qd)
    np.testing.assert_allclose(hi, np.minimum(309.42, 1146.0 - 984.987 * qd))
    np.testing.assert_allclose(lo, np.maximum(-309.42, -1146.0 - 984.987 * qd))


def test_gravity_is_gradient_of_potential(rng):
    p = deformopt.load_robot("planar3dof")
    q = random_configurations(p, rng, 10)
    h = 1e-6
    for qi in q:
        grad = [(p.energy(qi + h * e, np.zeros(3)) - p.energy(qi - h * e, np.zeros(3))) / (2 * h) for e in np.eye(3)]
        np.testing.assert_allclose(p.gravity_torque(qi), grad, atol=1e-6)
    # Arm stretched horizontally: joint 1 holds every link's weight at its lever arm.
    rb = p.rigid_body
    l = p.kinematics.link_lengths
    lever = np.array([rb.com[0], l[0] + rb.com[1], l[0] + l[1] + rb.com[2]])
    assert p.gravity_torque(np.zeros(3))[0] == pytest.approx(9.81 * rb.mass @ lever, rel=1e-12)


def test_inverse_and_forward_dynamics_invert_each_other(robot, rng):
    full = _full_robot(robot, rng).with_effect("torque_gain", gain=rng.uniform(0.8, 1.2, robot.dof)).with_effect(
        "joint_offset", offset=rng.normal(0, 0.02, robot.dof)
    )
    q = random_configurations(robot, rng, 100)
    qd, qdd = rng.normal(size=(2, 100, robot.dof))
    tau = full.inverse_dynamics(q, qd, qdd)
    np.testing.assert_allclose(full.forward_dynamics(q, qd, tau), qdd, atol=1e-9)
    # single sample in, single sample out
    assert full.inverse_dynamics(q[0], qd[0], qdd[0]).shape == (robot.dof,)


def test_model_is_the_sum_of_its_effects(robot, rng):
    full = _full_robot(robot, rng)
    q = random_configurations(robot, rng, 30)
    qd, qdd = rng.normal(size=(2, 30, robot.dof))
    total = full.effect_torque("rigid_body", q, qd, qdd) + sum(full.effect_torque(e, q, qd, qdd) for e in full.effect_names)
    np.testing.assert_allclose(full.inverse_dynamics(q, qd, qdd), total, atol=1e-10)


def test_every_regressor_times_parameters_is_the_effect_torque(robot, rng):
    full = _full_robot(robot, rng).with_effect("torque_gain", gain=rng.uniform(0.8, 1.2, robot.dof))
    q = random_configurations(robot, rng, 40)
    qd, qdd = rng.normal(size=(2, 40, robot.dof))
    linear = [n for n, cls in EFFECTS.items() if cls.linear_params]
    assert set(linear) == {"armature", "viscous_friction", "coulomb_friction", "stribeck_friction", "payload"}
    for name in linear:
        Y = full.regressor(name, q, qd, qdd)
        theta = full.effect(name).linear_values()
        assert Y.shape == (40, robot.dof, theta.size)
        np.testing.assert_allclose(Y @ theta, full.effect_torque(name, q, qd, qdd), atol=1e-11)
    with pytest.raises(InputError, match="no regressor"):
        full.regressor("torque_gain", q, qd, qdd)


def test_coulomb_sign_and_smooth_approximation(robot):
    robot = _without_coulomb(robot)
    r = robot.with_effect("coulomb_friction", coefficient=1.0)
    qd = np.array([[0.5] * robot.dof, [-0.5] * robot.dof, [0.0] * robot.dof])
    np.testing.assert_allclose(r.friction(qd)[:, 0] - robot.friction(qd)[:, 0], [1, -1, 0], atol=1e-12)
    smooth = np.asarray(r.smooth_functions.F(qd.T)).T
    exact = np.asarray(r.functions.F(qd.T)).T
    np.testing.assert_allclose(smooth[:2], exact[:2], atol=1e-12)  # tanh(50) = 1 to double precision
    assert smooth[2, 0] == 0.0


# ---- kinematics ---------------------------------------------------------------------------------
def test_fk_of_ik_is_identity(robot, rng):
    q = random_configurations(robot, rng, 200)
    x = robot.forward_kinematics(q)
    q_back = robot.inverse_kinematics(x)
    np.testing.assert_allclose(robot.forward_kinematics(q_back), x, atol=1e-12)
    np.testing.assert_allclose(q_back, q, atol=1e-9)  # same elbow branch


def test_jacobian_and_jdot_qd_against_finite_differences(robot, rng):
    h = 1e-6
    for q in random_configurations(robot, rng, 10):
        qd = rng.normal(size=robot.dof)
        J_fd = np.column_stack([(robot.forward_kinematics(q + h * e) - robot.forward_kinematics(q - h * e)) / (2 * h) for e in np.eye(robot.dof)])
        np.testing.assert_allclose(robot.jacobian(q), J_fd, atol=1e-8)
        jd_fd = (robot.jacobian(q + h * qd) - robot.jacobian(q - h * qd)) / (2 * h) @ qd
        np.testing.assert_allclose(robot.jdot_qd(q, qd), jd_fd, atol=1e-7)


def test_task_joint_round_trip(robot, rng):
    q = random_configurations(robot, rng, 50)
    qd, qdd = rng.normal(size=(2, 50, robot.dof))
    x, xd, xdd = robot.joint_to_task(q, qd, qdd)
    q2, qd2, qdd2 = robot.task_to_joint(x, xd, xdd)
    np.testing.assert_allclose(q2, q, atol=1e-9)
    np.testing.assert_allclose(qd2, qd, atol=1e-8)
    np.testing.assert_allclose(qdd2, qdd, atol=1e-7)


def test_unreachable_pose_reports_distance(robot):
    far = np.zeros(robot.dof)
    far[0] = 2.0
    with pytest.raises(UnreachableError) as exc:
        robot.inverse_kinematics(far)
    r_out = robot.kinematics.reach()[1]
    wrist_x = 2.0 - (robot.kinematics.link_lengths[2] if robot.dof == 3 else 0.0)
    assert exc.value.distance == pytest.approx(wrist_x - r_out)
    assert "outside the workspace" in str(exc.value)


def test_joint_limit_violation_is_unreachable():
    s = deformopt.load_robot("scara")
    # Elbow nearly straight: q2 < 0.05 rad violates the limit that keeps the arm off the singularity.
    x = s.forward_kinematics([0.3, 0.01])
    with pytest.raises(UnreachableError, match="q2"):
        s.inverse_kinematics(x)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_and_shape_errors(robot, bad):
    q = np.full(robot.dof, 0.5)
    q[0] = bad
    with pytest.raises(InputError, match="NaN or inf"):
        robot.inverse_dynamics(q, np.zeros(robot.dof), np.zeros(robot.dof))
    with pytest.raises(InputError, match="shape"):
        robot.mass_matrix(np.zeros(robot.dof + 1))
    with pytest.raises(InputError, match="samples"):
        robot.inverse_dynamics(np.zeros((3, robot.dof)), np.zeros((2, robot.dof)), np.zeros((3, robot.dof)))


def test_with_and_without_effect_return_new_models(robot):
    robot = _without_coulomb(robot)
    r2 = robot.with_effect("coulomb_friction", coefficient=0.3)
    assert "coulomb_friction" in r2.effect_names and "coulomb_friction" not in robot.effect_names
    r3 = r2.with_effect("coulomb_friction", coefficient=0.5)
    assert r3.effect("coulomb_friction").coefficient.tolist() == [0.5] * robot.dof
    assert r3.without_effect("coulomb_friction").fingerprint() == robot.fingerprint()
    with pytest.raises(InputError, match="unknown effect"):
        robot.with_effect("magic_friction", coefficient=1.0)
    with pytest.raises(RobotDescriptionError, match=">= 0"):
        robot.with_effect("viscous_friction", coefficient=-1.0)
    with pytest.raises(InputError, match="no effect"):
        robot.without_effect("payload")
    with pytest.raises(AttributeError):
        robot.name = "other"


def test_repo_robot_files_are_the_shipped_ones():
    assert sorted(p.name for p in robots_dir().glob("*.toml")) == ["double_pendulum.toml", "planar3dof.toml", "scara.toml"]
    assert pathlib.Path(deformopt.load_robot("scara").source).parent == robots_dir()


def test_numpy_closed_forms_match_the_casadi_functions(robot, rng):
    q = random_configurations(robot, rng, 20)
    qd = rng.normal(size=(20, robot.dof))
    f = robot.functions
    np.testing.assert_allclose(robot.forward_kinematics(q), np.asarray(f.fk(q.T)).T, atol=1e-14)
    np.testing.assert_allclose(robot.jacobian(q), np.asarray(f.jacobian(q.T)).reshape(robot.dof, 20, robot.dof).transpose(1, 0, 2), atol=1e-14)
    np.testing.assert_allclose(robot.jdot_qd(q, qd), np.asarray(f.jdot_qd(q.T, qd.T)).T, atol=1e-13)
    # The symbolic IK does not wrap q1 into (-pi, pi]: compare poses, and q2 (never wrapped).
    x = robot.forward_kinematics(q)
    q_sym = np.asarray(f.ik(x.T)).T
    np.testing.assert_allclose(robot.forward_kinematics(q_sym), x, atol=1e-12)
    np.testing.assert_allclose(q_sym[:, 1], robot.inverse_kinematics(x)[:, 1], atol=1e-12)
