"""Base model ``example-prior``: the exact denoiser of a Gaussian prior around "nearer toward the
bottom of the image" (disparity in [0,1]), latents = 4x4 average pooling. Any object with these
members runs through depthsync's sampler, both guidance terms and the stitching unchanged."""
import torch
import torch.nn.functional as F
from depthsync_plugins import Registration, hookimpl

from depthsync_tasks.protocols import SigmaSchedule


class ExamplePriorModel:
    name, version = "example-prior", "0.1.0"
    output_space, invariance = "disparity", "affine"  # decode returns disparity, up to scale and shift
    latent_channels, latent_scale, resolution_multiple = 1, 4, 8
    default_resolution = (64, 96)
    schedule = SigmaSchedule(0.002, 80.0, 7.0)  # latents live in [0,1], small next to sigma_max

    def __init__(self, spread: float = 0.1):
        if not float(spread) > 0:
            raise ValueError(f"example-prior: spread must be > 0, got {spread!r}")
        self.spread = float(spread)

    def encode_condition(self, rgb):  # [T,3,H,W] -> the prior mean as latents (any object may be returned)
        T, _, H, W = rgb.shape
        ramp = torch.linspace(0.2, 0.8, H, dtype=rgb.dtype, device=rgb.device)[:, None].expand(H, W)
        return self.encode(ramp.expand(T, H, W))

    def predict_clean(self, z, sigma, cond):  # E[x0 | z] for x0 ~ N(cond, spread^2), z = x0 + sigma n
        v = self.spread**2
        return cond + v / (v + sigma**2) * (z - cond)

    def encode(self, values):  # [T,H,W] in [0,1] -> [T,1,H/4,W/4]
        return F.avg_pool2d(values[:, None], self.latent_scale)

    def decode(self, latents):  # [T,1,h,w] -> [T,H,W], same device and dtype
        return F.interpolate(latents, scale_factor=self.latent_scale, mode="bilinear", align_corners=False)[:, 0]


@hookimpl
def depthsync_register_models():
    return [Registration("example-prior", ExamplePriorModel.version, ExamplePriorModel, "example: Gaussian prior")]
