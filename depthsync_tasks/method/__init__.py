"""The method: DepthSync's windowed, guided sampling of a base depth model.

* ``config``    the configuration (window, sampler, scale and geometry guidance, post-processing),
                presets and cache-key hashes
* ``windows``   the window partition and DepthCrafter's overlap blending weights
* ``sampler``   the windowed Euler sampler with guidance (:func:`denoise_window`, :func:`stitch_windows`)
* ``stitching`` the same stitch window by window (:func:`iter_stitched`: memory flat in video length)
* ``guidance``  scale guidance (forward, in latent space) and geometry guidance (backward, on depth)
* ``losses``    the four geometry-guidance losses and the depth optimisation, with C loops on CPU

Imports: protocols and geometry only (a test checks the directions).
"""
