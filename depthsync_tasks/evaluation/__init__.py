"""Evaluation against ground truth, one question per module:

* ``alignment``: which pixels count and how a prediction is put into the ground truth's units
  (one least-squares scale and shift per video, in disparity space);
* ``metrics``: AbsRel, delta1 (globally and per window), multi-frame consistency (MFC) and the
  consistency a flat prediction cannot win;
* ``poses``: camera poses from predicted depth, and their ATE / RPE;
* ``streaming``: the same numbers from frame readers, chunk by chunk, built on the functions above;
* ``scale_chain``: how well window overlaps tell the relative scale of consecutive windows."""
