"""The robot loader: config, joint/link order and limits, FK against the URDF chain and known poses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from idf.errors import ConfigError, ValidationError
from idf.robot import ROBOTS_DIR, Robot, RobotConfig, load_robot
from tests.conftest_ground_truth import READY, chain

JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
LINKS = ("link0", "link1", "link2", "link3", "link4", "link5", "link6", "link7", "hand")


@pytest.fixture(scope="module")
def panda() -> Robot:
    return load_robot("panda")


def test_panda_joints_links_and_limits(panda: Robot) -> None:
    assert panda.dof == 7 and panda.joint_names == JOINTS
    assert panda.link_names == LINKS and panda.num_links == 9
    ch = chain()
    lim = np.array([ch.limits(j) for j in JOINTS])
    np.testing.assert_array_equal(panda.lower, lim[:, 0])
    np.testing.assert_array_equal(panda.upper, lim[:, 1])
    np.testing.assert_array_equal(panda.velocity_limits, lim[:, 2])
    np.testing.assert_array_equal(panda.acceleration_limits, [15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
    # Franka datasheet values, e.g. joint 4 in [-3.0718, -0.0698] rad.
    assert panda.lower[3] == pytest.approx(-3.0718) and panda.upper[3] == pytest.approx(-0.0698)
    # One mesh per arm link; the hand is its mesh plus 4 boxes per finger.
    sizes = [len(ids) for ids in panda.link_geometry_ids]
    assert sizes == [1] * 8 + [9]
    names = [panda.geom_model.geometryObjects[i].name for i in panda.link_geometry_ids[8]]
    fingers = [f"panda_{side}finger_{i}" for side in ("left", "right") for i in range(4)]
    assert sorted(names) == sorted(["panda_hand_0", *fingers])


def test_fk_known_poses(panda: Robot) -> None:
    # q = 0 (by hand from the URDF): the arm points up, the flange points down at x = 0.088 m.
    q0 = np.zeros(7)
    np.testing.assert_allclose(panda.frame_pose(q0, "panda_link4")[:3, 3], [0.0825, 0, 0.649], atol=1e-12)
    np.testing.assert_allclose(panda.frame_pose(q0, "panda_link5")[:3, 3], [0, 0, 1.033], atol=1e-12)
    np.testing.assert_allclose(panda.frame_pose(q0, "panda_link7")[:3, 3], [0.088, 0, 1.033], atol=1e-12)
    hand = panda.frame_pose(q0, "panda_hand")
    np.testing.assert_allclose(hand[:3, 3], [0.088, 0, 0.926], atol=1e-12)
    np.testing.assert_allclose(hand[:3, 2], [0, 0, -1], atol=1e-12)  # approach axis down
    # hand frame yawed by -45 deg about its z: x axis = (cos 45, sin 45, 0) seen from above
    np.testing.assert_allclose(hand[:3, 0], [np.sqrt(0.5), np.sqrt(0.5), 0], atol=1e-12)
    tcp = panda.ee_pose(q0)
    np.testing.assert_allclose(tcp[:3, 3], [0.088, 0, 0.926 - 0.1034], atol=1e-12)
    # "ready" pose: flange at (0.3069, 0, 0.5903), TCP 10.34 cm below, pointing down.
    np.testing.assert_allclose(panda.frame_pose(READY, "panda_hand")[:3, 3], [0.30689, 0, 0.59028], atol=1e-5)
    tcp = panda.ee_pose(READY)
    np.testing.assert_allclose(tcp[:3, 3], [0.30689, 0, 0.48688], atol=1e-5)
    np.testing.assert_allclose(tcp[:3, 2], [0, 0, -1], atol=1e-12)


def test_geometry_placements_match_urdf_chain(panda: Robot) -> None:
    ch = chain()
    rng = np.random.default_rng(0)
    for q in [READY, *panda.random_configurations(4, rng)]:
        placements = panda.geometry_placements(q)
        for gid, go in enumerate(panda.geom_model.geometryObjects):
            link, index = go.name.rsplit("_", 1)
            want = ch.link_pose(link, q) @ ch.collisions(link)[int(index)].placement
            np.testing.assert_allclose(placements[gid].homogeneous, want, atol=1e-12, err_msg=go.name)


def test_ee_jacobian_matches_finite_differences(panda: Robot) -> None:
    rng = np.random.default_rng(1)
    q = panda.random_configurations(1, rng)[0]
    J = panda.ee_jacobian(q)
    T = panda.ee_pose(q)
    h = 1e-6
    fd = np.empty((6, 7))
    for j in range(7):
        e = np.zeros(7)
        e[j] = h
        Tp, Tm = panda.ee_pose(q + e), panda.ee_pose(q - e)
        fd[:3, j] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
        fd[3:, j] = pin.log3(Tp[:3, :3] @ Tm[:3, :3].T) / (2 * h)  # world-frame angular velocity
    np.testing.assert_allclose(J, fd, atol=1e-7)
    assert T.shape == (4, 4)


def test_check_q_and_random_configurations(panda: Robot) -> None:
    q = panda.random_configurations(1000, np.random.default_rng(2))
    assert q.shape == (1000, 7)
    assert np.all(q >= panda.lower) and np.all(q <= panda.upper)
    np.testing.assert_array_equal(panda.check_q(q), q)
    with pytest.raises(ValidationError, match=r"q: joint 3 value 0 rad"):
        panda.check_q(np.zeros(7))
    panda.check_q(np.zeros(7), limits=False)
    with pytest.raises(ValidationError, match=r"q: expected shape"):
        panda.check_q(np.zeros(8))
    with pytest.raises(ValidationError, match="finite"):
        panda.check_q(np.full(7, np.nan))


def test_copy_has_its_own_data(panda: Robot) -> None:
    other = panda.copy()
    assert other.data is not panda.data
    panda.ee_pose(READY)
    before = panda.data.oMi[7].homogeneous.copy()
    other.ee_pose(np.zeros(7))
    np.testing.assert_array_equal(panda.data.oMi[7].homogeneous, before)


PANDA_TOML = (ROBOTS_DIR / "panda.toml").read_text()


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda t: t.replace('name = "panda"\n', ""), r"missing keys \['name'\]"),
        (lambda t: t.replace('"panda_joint7"]', '"panda_joint8"]'), "joint 'panda_joint8' not in URDF"),
        (lambda t: t.replace('link7 = ["panda_link7"]', 'link7 = ["panda_link8"]'), "'panda_link8', which has no"),
        (lambda t: t.replace("20.0, 20.0]", "20.0]"), "acceleration_limits has 6 entries, expected 7"),
        (lambda t: t.replace("panda_finger_joint2 = 0.04\n", ""), "'panda_finger_joint2' is neither in 'joints'"),
        (lambda t: t.replace('ee_frame = "panda_hand_tcp"', 'ee_frame = "tool0"'), "ee_frame 'tool0' not in the URDF"),
        (lambda t: t.replace("panda.urdf", "nothing.urdf"), "URDF not found"),
        (lambda t: t + "\n[links\n", "robot config"),
    ],
)
def test_bad_config_is_a_config_error(tmp_path: Path, edit, match: str) -> None:
    path = tmp_path / "robot.toml"
    text = edit(PANDA_TOML)
    assert text != PANDA_TOML
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_robot(str(path))


def test_unknown_robot_lists_the_known_ones() -> None:
    with pytest.raises(ConfigError, match=r"robot 'ur5': unknown; expected one of \['panda'\]"):
        load_robot("ur5")
    with pytest.raises(ConfigError, match="robot config"):
        RobotConfig.from_file("/nonexistent/robot.toml")


def test_joints_out_of_urdf_order_are_refused(tmp_path: Path) -> None:
    src = (ROBOTS_DIR / "panda.toml").read_text().replace(
        '"panda_joint1", "panda_joint2",', '"panda_joint2", "panda_joint1",')
    path = tmp_path / "swapped.toml"
    path.write_text(src)
    with pytest.raises(ConfigError, match="kinematic order"):
        Robot(RobotConfig.from_file(path))


@pytest.mark.parametrize("method", ["ee_pose", "ee_jacobian", "geometry_placements"])
def test_single_configuration_methods_refuse_batches(method: str) -> None:
    robot = load_robot("panda", shared=True)
    with pytest.raises(ValidationError, match=r"expected shape \(7\)"):
        getattr(robot, method)(np.zeros((2, 7)))
    with pytest.raises(ValidationError, match=r"expected shape \(7\)"):
        robot.frame_pose(np.zeros((1, 7)), "panda_hand")
