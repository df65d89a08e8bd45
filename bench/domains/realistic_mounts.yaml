# realistic_close.yaml plus plates mounted on the flange beside the tool in 40 % of scenes
# (calibration boards, brackets, camera mounts: `AppearanceConfig.p_tool_attachment`), half of
# them printed with a board pattern, and a stand-in gripper in 35 % as before.
render: {supersample: 2, max_faces_per_mesh: 4000}
randomization:
  appearance: {p_original_colors: 0.6, p_tool_attachment: 0.4}
  camera: {p_partial_aim_tool: 0.35, partial_tool_distance_m: [0.25, 0.5]}
