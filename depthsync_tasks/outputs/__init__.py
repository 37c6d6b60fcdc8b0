"""Outputs: turning depth into pictures and files a user takes away (``visualize``: colour maps,
side-by-side frames, mp4 writing)."""
