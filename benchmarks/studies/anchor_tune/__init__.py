"""Which smoothing width and prior weight of post.anchor (known-cameras), and what the post geometry adds."""
