# Cameras far from the robot: full views in which the robot's link origins span 12-30 % of the
# image (the default full views: 35-90 %), as from a camera across the room or a wide lens. The
# rest as realistic.yaml. For checking detection of a robot smaller than the network was trained
# on (`CalibrationConfig.detect_zoom_below`); not used for training.
p_episode_partial: 0.0
render: {supersample: 2, max_faces_per_mesh: 4000}
randomization:
  appearance: {p_original_colors: 0.6}
  camera: {full_fill: [0.12, 0.3]}
