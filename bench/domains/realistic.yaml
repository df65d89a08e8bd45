# Closer to real cameras and real Pandas: the robot rendered at twice the resolution and averaged
# down (anti-aliased outlines, as from a high-resolution sensor downscaled), meshes with 4000
# faces each instead of 1000, and the robot's own materials in 60 % of scenes instead of 45 %.
render: {supersample: 2, max_faces_per_mesh: 4000}
randomization:
  appearance: {p_original_colors: 0.6}
