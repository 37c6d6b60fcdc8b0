"""How much the camera moves against how much it turns: the threshold post.anchor_min_parallax_ratio."""
