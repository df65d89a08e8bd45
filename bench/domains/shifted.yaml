# A domain the built-in model was not pre-trained on (its training data used the defaults):
# every link textured, never the original colours, always another tool, dim hard light with
# shadows, only photo backgrounds, strong sensor noise and blur.
p_episode_partial: 0.3
randomization:
  appearance: {p_original_colors: 0.0, p_textured_link: 0.7, p_hide_tool: 0.0, p_stand_in_tool: 1.0}
  lighting: {ambient: [0.08, 0.2], diffuse: [0.6, 0.95], specular: [0.3, 0.8], p_shadow: 1.0}
  background: {p_photo: 1.0, p_builtin_photo: 1.0}
  image: {noise_std: [8.0, 14.0], p_blur: 0.8, blur_sigma_px: [0.8, 1.8], saturation: 0.6}
