"""The joint bilateral upsampler's parameters, chosen on training sequences only."""
