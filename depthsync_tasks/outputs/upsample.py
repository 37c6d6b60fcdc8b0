"""Depth at the input's resolution: guided upsampling of a low-resolution prediction by the
full-resolution RGB frames (pure torch; no OpenCV contrib).

Why not OpenCV's ``ximgproc.guidedFilter``: it ships only in ``opencv-contrib-python(-headless)``,
which installs the same ``cv2`` module as the project's ``opencv-python-headless`` (pip lets
both be installed and one overwrites the other's files; OpenCV's own packaging notes say to
install only one of them), and its latest registry release (5.0.0.93) is older than the 5.1 the
project runs. The colour guided filter is short in torch:

* :func:`box_mean` ``(x [B,C,H,W], r)``: mean over the ``(2r+1)^2`` window, clipped at the
  borders (each pixel divided by the number of pixels its window covers), by cumulative sums;
* :func:`guided_filter` ``(guide [B,3,H,W], src [B,1,H,W], r, eps)``: He, Sun and Tang's guided
  filter with a colour guide (per-pixel 3x3 covariance solve): ``q = mean(a) . I + mean(b)``,
  where ``a = (Sigma_I + eps U)^-1 cov(I, p)`` and ``b = mean(p) - a . mean(I)`` in each window;
* :func:`upsample_guided` ``(values [T,h,w], rgb uint8 [T,H,W,3])``: the fast guided filter as a
  joint upsampler: coefficients fitted at the values' resolution against the area-averaged RGB,
  upsampled, applied to the full-resolution RGB (depth edges move onto the colour edges that
  bilinear interpolation smears over several pixels);
* :func:`upsample_joint_bilateral`: Kopf et al.'s joint bilateral upsampling, by default with a
  depth-edge gate (Chan et al. 2008's noise-aware blend): bilinear where the low-resolution values
  are smooth, joint bilateral only near their discontinuities (:func:`edge_gate`);
* :func:`upsample_bilinear`: the plain baseline (``align_corners=False``, like ``cv2.resize``).

Values are filtered in the model's space (disparity: smooth, bounded, the space the prediction
was made in); callers convert to depth afterwards.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["box_mean", "guided_filter", "upsample_bilinear", "upsample_guided", "guided_coefficients",
           "upsample_joint_bilateral", "edge_gate", "GUIDED_DEFAULTS", "JBU_DEFAULTS"]

#: the defaults of :func:`upsample_guided` (recorded with every upsampled result)
GUIDED_DEFAULTS = {"radius": 4, "eps": 1e-3, "chunk": 8}
#: the defaults of :func:`upsample_joint_bilateral`: spatial sigma in low-resolution pixels, range
#: sigma in RGB units of [0,1], the low-resolution window radius, the edge gate's threshold
#: (:func:`edge_gate`; ``None``: no gate, plain joint bilateral everywhere); chosen on training
#: sequences (``benchmarks/studies/upsample_tune/``), never on the evaluation sequences
JBU_DEFAULTS = {"sigma_spatial": 0.5, "sigma_range": 0.04, "radius": 2, "gate_tau": 0.06, "chunk": 4}
#: the gate's slope: alpha = sigmoid(GATE_SLOPE * (range / tau - 1)), 0.007 at range 0, 0.993 at 2 tau
GATE_SLOPE = 5.0


def _box_sum_axis(x: torch.Tensor, r: int, dim: int) -> torch.Tensor:
    n = x.shape[dim]
    c = torch.cumsum(x, dim=dim)
    zero = torch.zeros_like(c.narrow(dim, 0, 1))
    c = torch.cat([zero, c], dim=dim)  # c[k] = sum of x[:k]
    idx = torch.arange(n, device=x.device)
    hi = torch.clamp(idx + r + 1, max=n)
    lo = torch.clamp(idx - r, min=0)
    return c.index_select(dim, hi) - c.index_select(dim, lo)


def box_mean(x: torch.Tensor, r: int) -> torch.Tensor:
    """Mean of ``x [B,C,H,W]`` over the ``(2r+1) x (2r+1)`` window around each pixel, the window
    clipped to the image (divided by the number of pixels it covers)."""
    if x.ndim != 4:
        raise ValueError(f"box_mean expects [B,C,H,W], got shape {tuple(x.shape)}")
    if r < 0:
        raise ValueError(f"radius must be >= 0, got {r}")
    H, W = x.shape[-2:]
    s = _box_sum_axis(_box_sum_axis(x, r, 2), r, 3)
    ones = torch.ones((1, 1, H, W), dtype=x.dtype, device=x.device)
    n = _box_sum_axis(_box_sum_axis(ones, r, 2), r, 3)
    return s / n


def guided_filter(guide: torch.Tensor, src: torch.Tensor, r: int, eps: float) -> torch.Tensor:
    """Colour guided filter: ``guide [B,3,H,W]`` (float, e.g. RGB in [0,1]), ``src [B,1,H,W]``
    -> filtered ``[B,1,H,W]`` = ``mean(a) . I + mean(b)`` (:func:`guided_coefficients`)."""
    ma, mb = guided_coefficients(guide, src, r, eps)
    return ((ma * guide.float()).sum(1, keepdim=True) + mb).to(src.dtype)


def guided_coefficients(guide: torch.Tensor, src: torch.Tensor, r: int,
                        eps: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The window-averaged linear coefficients of the colour guided filter: ``(mean(a) [B,3,H,W],
    mean(b) [B,1,H,W])`` of ``guide [B,3,H,W]`` and ``src [B,1,H,W]``. ``r`` window radius in
    pixels, ``eps`` regularisation (in guide variance units: a window whose colour varies less than
    ``sqrt(eps)`` is smoothed like a box filter, one with strong colour edges follows them). Computed in
    float32."""
    if guide.ndim != 4 or guide.shape[1] != 3:
        raise ValueError(f"guide must be [B,3,H,W], got shape {tuple(guide.shape)}")
    if src.ndim != 4 or src.shape[1] != 1 or src.shape[0] != guide.shape[0] or src.shape[2:] != guide.shape[2:]:
        raise ValueError(f"src must be [B,1,H,W] matching the guide {tuple(guide.shape)}, got {tuple(src.shape)}")
    if not eps > 0:
        raise ValueError(f"eps must be > 0, got {eps}")
    g, p = guide.float(), src.float()
    mg = box_mean(g, r)  # [B,3,H,W]
    mp = box_mean(p, r)  # [B,1,H,W]
    cov_gp = box_mean(g * p, r) - mg * mp  # [B,3,H,W]
    # the 3x3 colour covariance per pixel (6 distinct entries)
    pairs = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    prods = torch.cat([g[:, i:i + 1] * g[:, j:j + 1] for i, j in pairs], dim=1)
    m_prod = box_mean(prods, r)
    var = {}
    for k, (i, j) in enumerate(pairs):
        var[i, j] = m_prod[:, k] - mg[:, i] * mg[:, j] + (eps if i == j else 0.0)  # [B,H,W]
    # (Sigma + eps U)^-1 cov by the symmetric 3x3 inverse (cofactors), per pixel
    s00, s01, s02, s11, s12, s22 = var[0, 0], var[0, 1], var[0, 2], var[1, 1], var[1, 2], var[2, 2]
    c00 = s11 * s22 - s12 * s12
    c01 = s02 * s12 - s01 * s22
    c02 = s01 * s12 - s02 * s11
    c11 = s00 * s22 - s02 * s02
    c12 = s01 * s02 - s00 * s12
    c22 = s00 * s11 - s01 * s01
    det = s00 * c00 + s01 * c01 + s02 * c02
    v0, v1, v2 = cov_gp[:, 0], cov_gp[:, 1], cov_gp[:, 2]
    a = torch.stack([c00 * v0 + c01 * v1 + c02 * v2, c01 * v0 + c11 * v1 + c12 * v2,
                     c02 * v0 + c12 * v1 + c22 * v2], dim=1) / det[:, None]  # [B,3,H,W]
    b = mp - (a * mg).sum(1, keepdim=True)  # [B,1,H,W]
    return box_mean(a, r), box_mean(b, r)


def _as_tensor(values) -> torch.Tensor:
    v = values.detach().cpu() if isinstance(values, torch.Tensor) else torch.from_numpy(np.asarray(values))
    if v.ndim != 3:
        raise ValueError(f"values must be [T,h,w], got shape {tuple(v.shape)}")
    return v.float()


def upsample_bilinear(values, height: int, width: int) -> np.ndarray:
    """``values [T,h,w]`` -> float32 ``[T,height,width]``, bilinear (half-pixel centres, as
    ``cv2.resize`` and ``torch`` with ``align_corners=False``)."""
    v = _as_tensor(values)
    out = F.interpolate(v[:, None], size=(int(height), int(width)), mode="bilinear", align_corners=False)
    return out[:, 0].numpy().astype(np.float32)


def upsample_guided(values, rgb, radius: int = GUIDED_DEFAULTS["radius"], eps: float = GUIDED_DEFAULTS["eps"],
                    chunk: int = GUIDED_DEFAULTS["chunk"], progress=None) -> np.ndarray:
    """Guided upsampling of ``values [T,h,w]`` (model space) by ``rgb`` (uint8 ``[T,H,W,3]``, the
    full-resolution frames) -> float32 ``[T,H,W]``.

    He and Sun's fast guided filter used for joint upsampling: the RGB is area-averaged to
    ``h x w`` (each low-resolution value is an area average too, so a pixel that straddles an
    edge mixes colour and value with the same weights and the local linear model holds across
    it); the guided filter's coefficients are computed there (``radius`` in low-resolution
    pixels, ``eps``), upsampled bilinearly and applied to the full-resolution RGB:
    ``q = mean(a)_up . I + mean(b)_up``. A depth edge then follows the colour edge at full
    resolution instead of the several-pixel ramp of bilinear interpolation. ``chunk`` frames are
    done at a time; ``progress(done_frames)`` is called after each chunk."""
    v = _as_tensor(values)
    rgb = np.asarray(rgb)
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.shape[0] != v.shape[0]:
        raise ValueError(f"rgb must be [T,H,W,3] with T={v.shape[0]} frames like values, got shape {rgb.shape}")
    T, H, W = rgb.shape[:3]
    h, w = v.shape[1:]
    out = np.empty((T, H, W), np.float32)
    step = max(1, int(chunk))
    for s in range(0, T, step):
        e = min(T, s + step)
        guide = torch.from_numpy(np.ascontiguousarray(rgb[s:e])).permute(0, 3, 1, 2).float() / 255.0  # [t,3,H,W]
        low = F.adaptive_avg_pool2d(guide, (h, w))  # [t,3,h,w] area average
        ma, mb = guided_coefficients(low, v[s:e, None], int(radius), eps)
        ma = F.interpolate(ma, size=(H, W), mode="bilinear", align_corners=False)
        mb = F.interpolate(mb, size=(H, W), mode="bilinear", align_corners=False)
        out[s:e] = ((ma * guide).sum(1) + mb[:, 0]).numpy()
        if progress is not None:
            progress(e)
    return out


def _lowres_taps(n_high: int, n_low: int, radius: int) -> tuple[torch.Tensor, torch.Tensor]:
    """For each of ``n_high`` output positions: the indices ``[2r, n_high]`` of the low-resolution
    samples around it (clamped to the border) and their signed distances in low-resolution pixels
    (half-pixel centres, as bilinear interpolation with ``align_corners=False``)."""
    u = (torch.arange(n_high, dtype=torch.float64) + 0.5) * (n_low / n_high) - 0.5  # [n_high]
    base = torch.floor(u).long()
    offs = torch.arange(-radius + 1, radius + 1)  # 2r taps: radius-1 below .. radius above
    idx = base[None, :] + offs[:, None]  # [2r, n_high]
    dist = u[None, :] - idx.double()
    return idx.clamp(0, n_low - 1), dist.float()


def edge_gate(values: torch.Tensor, tau: float) -> torch.Tensor:
    """The weight of the joint bilateral result, ``[T,h,w]`` in (0, 1), from ``values [T,h,w]``:
    ``alpha = sigmoid(GATE_SLOPE * (range / tau - 1))``, ``range`` the max minus min of the 3x3
    neighbourhood (clipped at the border) divided by the frame's 5-95 % spread of values (so the
    gate is invariant to the affine ambiguity of a relative disparity). Near 0 on smooth surfaces,
    where bilinear interpolation is already right and colour texture would only add noise; near 1
    at the values' discontinuities, where the colour edge tells which side a pixel is on."""
    if not tau > 0:
        raise ValueError(f"gate_tau must be > 0 (or None for no gate), got {tau}")
    x = values.float()
    q = torch.quantile(x.reshape(x.shape[0], -1), torch.tensor([0.05, 0.95]), dim=1)  # [2,T]
    spread = (q[1] - q[0]).clamp_min(1e-12)[:, None, None]
    x4 = x[:, None]
    rng = (F.max_pool2d(x4, 3, 1, 1) + F.max_pool2d(-x4, 3, 1, 1))[:, 0] / spread  # max - min
    return torch.sigmoid(GATE_SLOPE * (rng / tau - 1.0))


def upsample_joint_bilateral(values, rgb, sigma_spatial: float = JBU_DEFAULTS["sigma_spatial"],
                             sigma_range: float = JBU_DEFAULTS["sigma_range"], radius: int = JBU_DEFAULTS["radius"],
                             gate_tau: float | None = JBU_DEFAULTS["gate_tau"],
                             chunk: int = JBU_DEFAULTS["chunk"], progress=None) -> np.ndarray:
    """Joint bilateral upsampling (Kopf et al., 2007) of ``values [T,h,w]`` by ``rgb`` (uint8
    ``[T,H,W,3]``, the full-resolution frames) -> float32 ``[T,H,W]``.

    Each output pixel ``p`` is a weighted mean of the ``(2*radius)^2`` low-resolution values ``q``
    around it: ``w = exp(-|u_p - q|^2 / 2 sigma_spatial^2) * exp(-|I_p - I_q|^2 / 2 sigma_range^2)``,
    with ``u_p`` the position of ``p`` in low-resolution pixels, ``I_p`` its full-resolution colour
    and ``I_q`` the area-averaged colour of the low-resolution pixel ``q`` (each low-resolution
    value is an area average too). The result is a convex combination of predicted values, so it
    cannot imprint image texture into the depth (the guided filter's linear colour model can); at
    a colour edge the samples on the other side get little weight, so a depth edge follows the
    colour edge instead of bilinear interpolation's several-pixel ramp. A pixel whose colour
    matches no neighbour falls back to the spatial weights.

    With ``gate_tau`` (the default), the result is ``alpha * JBU + (1 - alpha) * bilinear`` with
    ``alpha`` = :func:`edge_gate` at low resolution, upsampled bilinearly (Chan et al. 2008, blended
    on the outputs): plain joint bilateral degrades smooth, textured surfaces of a sharp input
    (measured on an oracle input); ``gate_tau=None`` is plain joint bilateral. ``chunk`` frames at a
    time; ``progress(done_frames)`` after each chunk."""
    v = _as_tensor(values)
    rgb = np.asarray(rgb)
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.shape[0] != v.shape[0]:
        raise ValueError(f"rgb must be [T,H,W,3] with T={v.shape[0]} frames like values, got shape {rgb.shape}")
    if gate_tau is not None and not gate_tau > 0:
        raise ValueError(f"gate_tau must be > 0 (or None for no gate), got {gate_tau}")
    if not (sigma_spatial > 0 and sigma_range > 0 and int(radius) >= 1):
        raise ValueError(f"sigma_spatial and sigma_range must be > 0 and radius >= 1, got {sigma_spatial}, "
                         f"{sigma_range}, {radius}")
    T, H, W = rgb.shape[:3]
    h, w = v.shape[1:]
    iy, dy = _lowres_taps(H, h, int(radius))  # [k,H]
    ix, dx = _lowres_taps(W, w, int(radius))  # [k,W]
    wy = torch.exp(-dy ** 2 / (2 * sigma_spatial ** 2))
    wx = torch.exp(-dx ** 2 / (2 * sigma_spatial ** 2))
    inv2r = 1.0 / (2 * sigma_range ** 2)
    out = np.empty((T, H, W), np.float32)
    step = max(1, int(chunk))
    for s in range(0, T, step):
        e = min(T, s + step)
        guide = torch.from_numpy(np.ascontiguousarray(rgb[s:e])).permute(0, 3, 1, 2).float() / 255.0  # [t,3,H,W]
        low = F.adaptive_avg_pool2d(guide, (h, w))  # [t,3,h,w]
        val = v[s:e]  # [t,h,w]
        num = torch.zeros((e - s, H, W))
        den = torch.zeros((e - s, H, W))
        num_s = torch.zeros((e - s, H, W))
        den_s = torch.zeros((e - s, H, W))
        for a in range(iy.shape[0]):
            rows_v = val[:, iy[a]]  # [t,H,w]
            rows_c = low[:, :, iy[a]]  # [t,3,H,w]
            for b in range(ix.shape[0]):
                q_v = rows_v[:, :, ix[b]]  # [t,H,W]
                q_c = rows_c[:, :, :, ix[b]]  # [t,3,H,W]
                ws = (wy[a][:, None] * wx[b][None, :])[None]  # [1,H,W]
                wr = torch.exp(-((guide - q_c) ** 2).sum(1) * inv2r)  # [t,H,W]
                wgt = ws * wr
                num += wgt * q_v
                den += wgt
                num_s += ws * q_v
                den_s += ws
        # where the colour matches no neighbour (den ~ 0) the spatial weights take over smoothly
        floor = 1e-3 * den_s
        res = (num + floor * num_s / den_s) / (den + floor)
        if gate_tau is not None:
            alpha = F.interpolate(edge_gate(val, gate_tau)[:, None], size=(H, W), mode="bilinear", align_corners=False)
            bil = F.interpolate(val[:, None], size=(H, W), mode="bilinear", align_corners=False)
            res = alpha[:, 0] * res + (1 - alpha[:, 0]) * bil[:, 0]
        out[s:e] = res.numpy()
        if progress is not None:
            progress(e)
    return out

