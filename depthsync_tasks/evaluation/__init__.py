"""Evaluation: depth metrics with their alignments (AbsRel, delta1, per-window), multi-frame
consistency (MFC), poses from predicted depth and their ATE / RPE (``metrics``)."""
