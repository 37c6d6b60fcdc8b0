"""Whether visual odometry on point tracks holds one scale over a video, window by window."""
