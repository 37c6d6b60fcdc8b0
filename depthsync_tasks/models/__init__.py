"""The project's own small networks, the built-in plugins' computation:

* ``small_depth``   the small video depth diffusion model (``depthsync-small``): RGB encoder, denoising
                    U-Net, pixel-unshuffle latent space, EDM/x0 preconditioning, plain Euler sampling
* ``small_normals`` the small per-frame normal estimator (``depthsync-small-normals``)

Their training lives apart, in ``depthsync_tasks.training``.
"""
