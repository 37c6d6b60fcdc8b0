"""Outputs: turning depth into pictures and files a user takes away: ``visualize`` (colour maps,
side-by-side frames, mp4 writing), ``exports`` (npz, 16-bit PNG, OpenEXR, anchors; each writer
also takes a video in parts), ``colour`` (the mp4 export's robust range and colour bar),
``clouds`` (point clouds and PLY), ``files`` (atomic writing), ``upsample`` (guided upsampling)."""
