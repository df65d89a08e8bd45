"""Training loops: keypoint pre-training, visibility few-shot training, self-training."""
