# realistic.yaml plus a mount under the robot's base in 80 % of scenes (plates, discs, crosses of
# two bars, columns: `ClutterConfig.p_base_mount`), as real arms stand on adapter plates and
# pedestals, and plates mounted on the flange beside the tool in 30 % (`p_tool_attachment`).
render: {supersample: 2, max_faces_per_mesh: 4000}
randomization:
  appearance: {p_original_colors: 0.6, p_tool_attachment: 0.3}
  clutter: {p_base_mount: 0.8}
