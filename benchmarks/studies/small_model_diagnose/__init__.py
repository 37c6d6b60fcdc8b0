"""What limits the small base model: priors, motion cues, drift, anchors, sampling, validation noise."""
