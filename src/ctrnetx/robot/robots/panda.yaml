# Franka Emika Panda, from the URDF shipped in pybullet_data (works offline after install).
name: panda
urdf: pybullet_data://franka_panda/panda.urdf
base_link: panda_link0
joints: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
default_joint_values:
  panda_finger_joint1: 0.04   # gripper half-opening (m); panda_finger_joint2 mimics it
tool_links: [panda_hand, panda_leftfinger, panda_rightfinger]
flange_link: panda_link8
home_joint_values: [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
parts:
  base: [panda_link0, panda_link1]
  arm: [panda_link2, panda_link3, panda_link4, panda_link5]
  end_effector: [panda_link6, panda_link7, panda_link8, panda_hand, panda_leftfinger, panda_rightfinger, panda_grasptarget]
keypoint_sets:
  # CtRNet-X: 6 keypoints on the base link and 3 each on links 6 and 7, on the mesh surface.
  # Chosen by `ctrnetx.robot.mesh.sample_surface` (farthest-point, seed 0), rounded to mm.
  # None lies on the gripper, so they hold for any tool mounted on the flange.
  ctrnetx:
    points:
      - {name: base_0, link: panda_link0, xyz: [-0.146, 0.050, 0.002]}
      - {name: base_1, link: panda_link0, xyz: [0.043, -0.032, 0.140]}
      - {name: base_2, link: panda_link0, xyz: [-0.041, -0.087, 0.001]}
      - {name: base_3, link: panda_link0, xyz: [0.029, 0.071, 0.004]}
      - {name: base_4, link: panda_link0, xyz: [-0.067, 0.041, 0.110]}
      - {name: base_5, link: panda_link0, xyz: [0.059, -0.036, 0.022]}
      - {name: link6_0, link: panda_link6, xyz: [0.129, -0.051, -0.013]}
      - {name: link6_1, link: panda_link6, xyz: [-0.045, 0.013, 0.027]}
      - {name: link6_2, link: panda_link6, xyz: [0.074, 0.080, -0.022]}
      - {name: link7_0, link: panda_link7, xyz: [0.081, 0.040, 0.085]}
      - {name: link7_1, link: panda_link7, xyz: [-0.038, -0.038, 0.086]}
      - {name: link7_2, link: panda_link7, xyz: [-0.009, 0.046, 0.056]}
  # DREAM's evaluation keypoints: link-frame origins.
  dream:
    points:
      - {name: panda_link0, link: panda_link0}
      - {name: panda_link2, link: panda_link2}
      - {name: panda_link3, link: panda_link3}
      - {name: panda_link4, link: panda_link4}
      - {name: panda_link6, link: panda_link6}
      - {name: panda_link7, link: panda_link7}
      - {name: panda_hand, link: panda_hand}
