# realistic.yaml plus close-ups: a third of the partial views aim at the hand from 25-50 cm, so
# that the hand fills the image and the base is small or out of view (cameras close to the work,
# as in manipulation datasets).
render: {supersample: 2, max_faces_per_mesh: 4000}
randomization:
  appearance: {p_original_colors: 0.6}
  camera: {p_partial_aim_tool: 0.35, partial_tool_distance_m: [0.25, 0.5]}
