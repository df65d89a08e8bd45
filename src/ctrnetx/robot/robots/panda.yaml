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
  # `ctrnetx` plus 3 surface points on each of links 1-5 (same sampler), so that frames that show
  # only the middle of the arm still have keypoints. Still none on the gripper.
  dense:
    include: [ctrnetx]
    points:
      - {name: link1_0, link: panda_link1, xyz: [0.005, 0.053, -0.192]}
      - {name: link1_1, link: panda_link1, xyz: [0.001, -0.108, 0.046]}
      - {name: link1_2, link: panda_link1, xyz: [-0.053, -0.035, -0.079]}
      - {name: link2_0, link: panda_link2, xyz: [0.007, -0.194, -0.055]}
      - {name: link2_1, link: panda_link2, xyz: [0.005, 0.043, 0.111]}
      - {name: link2_2, link: panda_link2, xyz: [-0.051, -0.071, 0.020]}
      - {name: link3_0, link: panda_link3, xyz: [-0.052, -0.017, -0.121]}
      - {name: link3_1, link: panda_link3, xyz: [0.117, 0.091, 0.031]}
      - {name: link3_2, link: panda_link3, xyz: [0.023, -0.008, -0.004]}
      - {name: link4_0, link: panda_link4, xyz: [-0.128, 0.122, -0.031]}
      - {name: link4_1, link: panda_link4, xyz: [0.031, -0.034, 0.091]}
      - {name: link4_2, link: panda_link4, xyz: [-0.057, 0.004, -0.011]}
      - {name: link5_0, link: panda_link5, xyz: [-0.013, -0.053, -0.259]}
      - {name: link5_1, link: panda_link5, xyz: [0.005, 0.100, 0.051]}
      - {name: link5_2, link: panda_link5, xyz: [0.026, 0.090, -0.139]}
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
