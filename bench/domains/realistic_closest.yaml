# realistic_mounts.yaml with every partial view aimed at the hand from 12-30 cm through a wide lens
# (80-100 degrees across): the wrist and the tool fill the image, as when a scene camera sits right
# next to the work or the arm reaches towards it (a camera 15-25 cm from the wrist, as in the last
# frames of many manipulation episodes).
render: {supersample: 2, max_faces_per_mesh: 4000}
randomization:
  appearance: {p_original_colors: 0.6, p_tool_attachment: 0.4}
  camera: {p_partial_aim_tool: 1.0, partial_tool_distance_m: [0.12, 0.3], hfov_deg: [80, 100]}
