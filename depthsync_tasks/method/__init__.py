"""The method: DepthSync's windowed, guided sampling of a base depth model.

* ``config``    the configuration (window, sampler, scale and geometry guidance, post-processing),
                presets and cache-key hashes
* ``windows``   the window partition, DepthCrafter's overlap blending weights, a window's inputs and result
* ``sampler``   one window's Euler sampling with guidance (:func:`denoise_window`, the one
                per-window function: flows, API, benchmarks and tests call it)
* ``video``     every window of a video in memory, then the stitch (:func:`run_windows`)
* ``latents``   the latent spaces everything decodes through (a regression model's values, a VAE)
* ``stitching`` both stitches: the whole video at once (:func:`stitch_windows`) and window by
                window (:func:`iter_stitched`: memory flat in video length)
* ``guidance``  scale guidance (forward, in latent space) and geometry guidance (backward, on depth)
* ``losses``    the four geometry-guidance losses and the depth optimisation, with C loops on CPU

Imports: protocols and geometry only (a test checks the directions).
"""
