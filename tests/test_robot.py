import numpy as np
import pybullet as p
import pytest
import torch

from ctrnetx.errors import InputError
from ctrnetx.robot import load_robot
from ctrnetx.robot.spec import robot_from_urdf_model
from ctrnetx.robot.urdf import parse_urdf
from tests.conftest import random_joints

TWO_LINK = """
<robot name="two_link">
  <link name="base"/>
  <link name="upper"/>
  <link name="tip"/>
  <joint name="shoulder" type="revolute">
    <parent link="base"/><child link="upper"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3"/>
  </joint>
  <joint name="elbow" type="revolute">
    <parent link="upper"/><child link="tip"/>
    <origin xyz="0.5 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3"/>
  </joint>
</robot>
"""


def test_fk_matches_pybullet_link_frames(panda, rng):
    import pybullet_data

    cid = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(pybullet_data.getDataPath() + "/franka_panda/panda.urdf", useFixedBase=True, physicsClientId=cid)
        names = {p.getJointInfo(body, i, physicsClientId=cid)[12].decode(): i for i in range(p.getNumJoints(body, physicsClientId=cid))}
        joint_ids = {p.getJointInfo(body, i, physicsClientId=cid)[1].decode(): i for i in range(p.getNumJoints(body, physicsClientId=cid))}
        Q = random_joints(panda, 120, rng)
        T = panda.forward_kinematics(Q).numpy()
        worst = 0.0
        for b in range(len(Q)):
            for jn, val in zip(panda.joint_names, Q[b].tolist()):
                p.resetJointState(body, joint_ids[jn], val, physicsClientId=cid)
            for jn in ("panda_finger_joint1", "panda_finger_joint2"):
                p.resetJointState(body, joint_ids[jn], 0.04, physicsClientId=cid)
            for li, ln in enumerate(panda.link_names):
                if ln == "panda_link0":
                    continue
                st = p.getLinkState(body, names[ln], computeForwardKinematics=True, physicsClientId=cid)
                pos = np.array(st[4])
                R = np.array(p.getMatrixFromQuaternion(st[5])).reshape(3, 3)
                worst = max(worst, np.abs(T[b, li, :3, 3] - pos).max())
                assert np.allclose(T[b, li, :3, :3], R, atol=1e-6)
        assert worst < 1e-6
    finally:
        p.disconnect(cid)


def test_keypoint_sets(panda):
    kp = panda.keypoint_set("ctrnetx")
    assert len(kp) == 12
    assert kp.parts.count("base") == 6 and kp.parts.count("end_effector") == 6
    assert kp.links.count("panda_link0") == 6 and kp.links.count("panda_link6") == 3 and kp.links.count("panda_link7") == 3
    assert np.all(np.linalg.norm(kp.offsets, axis=1) > 0.02)  # spread, not at link origins
    dream = panda.keypoint_set("dream")
    assert dream.links == ("panda_link0", "panda_link2", "panda_link3", "panda_link4", "panda_link6", "panda_link7", "panda_hand")
    q = torch.zeros(3, 7, dtype=torch.float64)
    pts = panda.keypoints(q, "dream")
    assert pts.shape == (3, 7, 3)
    assert pts[0, 1, 2].item() == pytest.approx(0.333)


def test_surface_keypoints_lie_on_links(panda):
    """Each surface keypoint lies on a face of its own link's mesh (within 4 mm of a face's plane,
    inside its bounding circle), and its outward normal points away from the link's centroid."""
    kp = panda.keypoint_set("surface")
    assert len(kp) == 4 * sum(1 for ln in panda.link_names if panda.meshes(ln))
    assert set(kp.parts) <= set(panda.part_names)
    normals = panda.keypoint_normals("surface")
    assert np.isfinite(normals).all()  # NaN = on no face of its link
    outward = [(off - panda.link_centroid(ln)) @ n for ln, off, n in zip(kp.links, kp.offsets, normals)]
    assert np.mean(np.array(outward) > 0) > 0.9
    far = panda.keypoint_set("surface").offsets + 0.05 * normals  # 5 cm outside: on no face
    from ctrnetx.robot.mesh import link_mesh, surface_normals_at

    assert np.isnan(surface_normals_at(*link_mesh(panda.meshes(kp.links[0])), far[:1])).all()


def test_keypoints_gradcheck(panda):
    q = torch.tensor([[0.1, -0.3, 0.2, -1.5, 0.3, 1.2, 0.4]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: panda.keypoints(x, "ctrnetx"), (q,))


def test_inline_two_link_robot():
    robot = robot_from_urdf_model(parse_urdf(TWO_LINK))
    assert robot.joint_names == ("shoulder", "elbow")
    assert robot.link_names == ("base", "upper", "tip")
    q = torch.tensor([[np.pi / 2, 0.0], [0.0, np.pi / 2]], dtype=torch.float64)
    tip = robot.keypoints(q, "links")[:, 2]
    assert torch.allclose(tip, torch.tensor([[0.0, 0.5, 0.1], [0.5, 0.0, 0.1]], dtype=torch.float64), atol=1e-9)


def test_the_tool_part_is_the_part_holding_the_flange(panda):
    assert panda.tool_part == "end_effector"
    assert robot_from_urdf_model(parse_urdf(TWO_LINK)).tool_part is None  # no flange or tool named
    arm = {"parts": {"fixed": ["base"], "moving": ["upper", "tip"]}}
    assert robot_from_urdf_model(parse_urdf(TWO_LINK), {**arm, "flange_link": "tip"}).tool_part == "moving"
    assert robot_from_urdf_model(parse_urdf(TWO_LINK), {**arm, "tool_links": ["upper"]}).tool_part == "moving"
    assert robot_from_urdf_model(parse_urdf(TWO_LINK), {"parts": {"fixed": ["base"]}, "flange_link": "tip"}).tool_part is None


def test_bad_inputs(panda, tmp_path):
    with pytest.raises(InputError, match="7 joints"):
        panda.forward_kinematics(torch.zeros(2, 6))
    with pytest.raises(InputError, match="NaN"):
        panda.forward_kinematics(torch.full((1, 7), float("nan")))
    with pytest.raises(InputError, match="unknown robot"):
        load_robot("not_a_robot")
    with pytest.raises(InputError, match="not found"):
        load_robot(str(tmp_path / "missing.urdf"))
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot><link name='a'></robot>")
    with pytest.raises(InputError, match="not valid XML"):
        load_robot(str(bad))
    cyc = tmp_path / "two_roots.urdf"
    cyc.write_text("<robot name='r'><link name='a'/><link name='b'/></robot>")
    with pytest.raises(InputError, match="one root"):
        load_robot(str(cyc))
    with pytest.raises(InputError, match="no keypoint set"):
        panda.keypoint_set("nope")


def test_dense_set_includes_ctrnetx_then_the_arm(panda):
    dense, base = panda.keypoint_set("dense"), panda.keypoint_set("ctrnetx")
    assert dense.names[: len(base)] == base.names
    assert np.allclose(dense.offsets[: len(base)], base.offsets)
    assert dense.parts.count("arm") == 12 and len(dense) == 27
    assert not set(dense.links) & set(panda.tool_links)


def test_include_of_an_unknown_set_is_refused():
    spec = {"keypoint_sets": {"a": {"include": ["nope"]}}}
    with pytest.raises(InputError, match="includes 'nope'"):
        robot_from_urdf_model(parse_urdf(TWO_LINK), spec)


def test_shrunk_keypoints_move_towards_the_link_centroid(panda):
    q = torch.zeros(1, panda.num_joints, dtype=torch.float64)
    on_mesh = panda.keypoints(q, "ctrnetx")
    centre = panda.keypoints(q, "ctrnetx", shrink=0.0)
    half = panda.keypoints(q, "ctrnetx", shrink=0.5)
    assert torch.allclose(half, 0.5 * (on_mesh + centre), atol=1e-9)
    kps = panda.keypoint_set("ctrnetx")
    base = [i for i, ln in enumerate(kps.links) if ln == "panda_link0"]
    # every base keypoint collapses onto one point, the base mesh's centroid (inside its bounding box)
    assert torch.allclose(centre[0, base], centre[0, base[:1]].expand(len(base), 3), atol=1e-9)
    assert not torch.allclose(on_mesh[0, base], centre[0, base], atol=1e-3)
    c = panda.link_centroid("panda_link0")
    assert np.all(np.abs(c) < 0.3)


@pytest.mark.parametrize("joint_xml, message", [
    ('<joint name="j2" type="revolute"><parent link="b"/><child link="c"/><axis xyz="0 0 1"/><limit lower="-1" upper="1"/><mimic joint="nope"/></joint>', "mimics joint 'nope'"),
    ('<joint name="j2" type="revolute"><parent link="b"/><child link="c"/><axis xyz="0 0 1"/><limit lower="low" upper="1"/></joint>', "limit lower"),
])
def test_bad_urdf_joints_are_input_errors(tmp_path, joint_xml, message):
    from ctrnetx.errors import InputError
    from ctrnetx.robot.urdf import parse_urdf

    xml = ('<robot name="r"><link name="a"/><link name="b"/><link name="c"/>'
           '<joint name="j1" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/><limit lower="-1" upper="1"/></joint>'
           + joint_xml + '</robot>')
    with pytest.raises(InputError, match=message):
        parse_urdf(xml)
