"""BatchedFK against pinocchio: the Panda, a synthetic model with unaligned/prismatic joints."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pinocchio as pin
import pytest
import torch

from idf.control.batched_fk import BatchedFK, rotation_error
from idf.errors import ConfigError, IdfError, ValidationError
from idf.robot import load_robot

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(scope="module")
def robot():
    return load_robot("panda")


@pytest.fixture(scope="module")
def fk(robot):
    return BatchedFK(robot)


@pytest.mark.parametrize("device", DEVICES)
def test_ee_pose_matches_pinocchio(robot, fk, device):
    rng = np.random.default_rng(0)
    q = robot.random_configurations(64, rng)
    p, R = fk.ee_pose(torch.tensor(q, dtype=torch.float64, device=device))
    p, R = p.cpu().numpy(), R.cpu().numpy()
    for i in range(len(q)):
        T = robot.ee_pose(q[i])
        np.testing.assert_allclose(p[i], T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(R[i], T[:3, :3], atol=1e-12)


@pytest.mark.parametrize("device", DEVICES)
def test_float32_batch_shape_and_accuracy(robot, fk, device):
    """(N, H, dof) batches keep their shape; float32 is within 2e-6 m of pinocchio (measured on
    the CPU: 1.4e-7 m), at every state of the batch."""
    rng = np.random.default_rng(1)
    q = robot.random_configurations(5 * 6, rng).reshape(5, 6, 7)
    p, R = fk.ee_pose(torch.tensor(q, dtype=torch.float32, device=device))
    assert p.shape == (5, 6, 3) and R.shape == (5, 6, 3, 3) and p.dtype == torch.float32
    for n, h in np.ndindex(5, 6):
        T = robot.ee_pose(q[n, h])
        np.testing.assert_allclose(p[n, h].cpu().numpy(), T[:3, 3], atol=2e-6)
        np.testing.assert_allclose(R[n, h].cpu().numpy(), T[:3, :3], atol=2e-6)


def test_every_frame_matches_pinocchio(robot, fk):
    rng = np.random.default_rng(2)
    q = robot.random_configurations(16, rng)
    names = [f.name for f in robot.model.frames]
    p, R = fk.frame_poses(torch.tensor(q), names)
    assert p.shape == (16, len(names), 3)
    for i in range(len(q)):
        for k, name in enumerate(names):
            T = robot.frame_pose(q[i], name)
            np.testing.assert_allclose(p[i, k].numpy(), T[:3, 3], atol=1e-12)
            np.testing.assert_allclose(R[i, k].numpy(), T[:3, :3], atol=1e-12)
    # frame ids work like names
    fid = robot.model.getFrameId("panda_link4")
    p_id, _ = fk.frame_poses(torch.tensor(q), [fid])
    np.testing.assert_allclose(p_id[:, 0].numpy(), p[:, names.index("panda_link4")].numpy())


def _synthetic_model() -> pin.Model:
    """A 4-joint tree-free chain: unaligned revolute, prismatic X, RY, unaligned prismatic."""
    rng = np.random.default_rng(3)
    m = pin.Model()
    joints = [
        pin.JointModelRevoluteUnaligned(np.array([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81])),
        pin.JointModelPX(),
        pin.JointModelRY(),
        pin.JointModelPrismaticUnaligned(np.array([1.0, 2.0, -2.0]) / 3.0),
    ]
    parent = 0
    for i, jm in enumerate(joints):
        placement = pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(size=3) * 0.2)
        parent = m.addJoint(parent, jm, placement, f"j{i}")
        m.addJointFrame(parent)
        m.addFrame(pin.Frame(f"body{i}", parent, m.nframes - 1, pin.SE3.Identity(), pin.FrameType.BODY))
    tip = pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(size=3) * 0.1)
    m.addFrame(pin.Frame("tip", parent, m.nframes - 1, tip, pin.FrameType.OP_FRAME))
    m.lowerPositionLimit[:] = -2.0
    m.upperPositionLimit[:] = 2.0
    return m


def test_unaligned_and_prismatic_joints_are_read_from_the_model():
    model = _synthetic_model()
    fake = SimpleNamespace(model=model, dof=model.nq, name="synthetic", config=SimpleNamespace(ee_frame="tip"))
    fk = BatchedFK(fake)
    data = model.createData()
    rng = np.random.default_rng(4)
    q = rng.uniform(-2, 2, size=(20, model.nq))
    p, R = fk.ee_pose(torch.tensor(q))
    for i in range(len(q)):
        pin.forwardKinematics(model, data, q[i])
        pin.updateFramePlacements(model, data)
        T = data.oMf[model.getFrameId("tip")]
        np.testing.assert_allclose(p[i].numpy(), T.translation, atol=1e-12)
        np.testing.assert_allclose(R[i].numpy(), T.rotation, atol=1e-12)


def test_unsupported_joint_is_refused():
    m = pin.Model()
    m.addJoint(0, pin.JointModelSpherical(), pin.SE3.Identity(), "ball")
    fake = SimpleNamespace(model=m, dof=m.nq, name="ball", config=SimpleNamespace(ee_frame="ball"))
    with pytest.raises(ConfigError, match="ball"):
        BatchedFK(fake)


def test_rotation_error_is_sin_half_angle():
    rng = np.random.default_rng(5)
    R0 = pin.exp3(rng.normal(size=3))
    for theta in [0.0, 0.1, 1.0, 3.0]:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = R0 @ pin.exp3(theta * axis)
        err = rotation_error(torch.tensor(R), torch.tensor(R0))
        assert float(err) == pytest.approx(np.sin(theta / 2), abs=1e-6)


def test_bad_inputs_name_the_argument(fk):
    with pytest.raises(ValidationError, match=r"q: expected shape \(\.\.\., 7\)"):
        fk.ee_pose(torch.zeros(3, 6))
    with pytest.raises(ValidationError, match="torch.Tensor"):
        fk.ee_pose(np.zeros(7))
    with pytest.raises(ValidationError, match="floating"):
        fk.ee_pose(torch.zeros(7, dtype=torch.int64))
    with pytest.raises(IdfError, match="unknown frame 'nope'"):
        fk.frame_poses(torch.zeros(7), ["nope"])
