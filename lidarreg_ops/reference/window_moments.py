"""Plain-PyTorch reference of :func:`lidarreg_ops.window_moments`."""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["window_moments"]


def window_moments(image: torch.Tensor, mask: torch.Tensor, centres: torch.Tensor, radius: float,
                   block: tuple[int, int], window: tuple[int, int], dilation: tuple[int, int],
                   offset: tuple[int, int], wrap: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The moments of every centre's window of image points, by one ``unfold`` of the image.

    See :func:`lidarreg_ops.window_moments` for the arguments and the results; float64
    throughout (the offsets of float32 points from their centre are exact in float64).
    """
    B, H, W, _ = image.shape
    _, h, w, _ = centres.shape
    (sh, sw), (kr, kc), (dh, dw), (ph, pw) = block, window, dilation, offset
    zero = torch.zeros((), dtype=torch.float64, device=image.device)
    x = torch.where(mask[..., None], image.double(), zero)
    x = torch.cat([x.permute(0, 3, 1, 2), mask[:, None].double()], 1)  # (B, 4, H, W)
    x = F.pad(x, (0, max(w * sw - W, 0), 0, max(h * sh - H, 0)))  # whole blocks
    Wp = x.shape[-1]
    # columns -pw .. Wp + pw of the block grid: wrapped around the azimuth, or outside (empty)
    cols = torch.arange(-pw, w * sw - pw + (kc - 1) * dw + 1, device=image.device)
    x = x[..., cols % Wp] * (torch.ones_like(cols, dtype=torch.bool) if wrap else (cols >= 0) & (cols < Wp))
    rows_needed = (h - 1) * sh + (kr - 1) * dh + 1
    x = F.pad(x, (0, 0, ph, max(rows_needed - ph - x.shape[-2], 0)))
    unf = F.unfold(x, (kr, kc), dilation=(dh, dw), stride=(sh, sw))  # (B, 4 K, L')
    L = h * w
    unf = unf.reshape(B, 4, kr * kc, -1)
    # unfold's grid of windows: ((Hx - span_r) // sh + 1) x ((Wx - span_c) // sw + 1); keep h x w
    n_r = (x.shape[-2] - (kr - 1) * dh - 1) // sh + 1
    n_c = (x.shape[-1] - (kc - 1) * dw - 1) // sw + 1
    unf = unf.reshape(B, 4, kr * kc, n_r, n_c)[:, :, :, :h, :w].reshape(B, 4, kr * kc, L)
    centre = centres.double().reshape(B, L, 3).transpose(1, 2).unsqueeze(2)  # (B, 3, 1, L)
    d = unf[:, :3] - centre  # (B, 3, K, L)
    dd = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]
    inside = (unf[:, 3] > 0.5) & (dd <= float(radius) * float(radius))  # (B, K, L)
    wgt = inside.double()
    count = inside.sum(1)  # (B, L)
    inv = 1.0 / count.clamp_min(1).double()
    wd = d * wgt.unsqueeze(1)
    mean = wd.sum(2) * inv.unsqueeze(1)  # (B, 3, L)
    cov = torch.stack([(wd[:, i] * d[:, j]).sum(1) * inv - mean[:, i] * mean[:, j]
                       for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))], -1)  # (B, L, 6)
    rows = inside.reshape(B, kr, kc, L).any(2).sum(1)  # (B, L)
    return (count.to(torch.int32).reshape(B, h, w), mean.transpose(1, 2).reshape(B, h, w, 3),
            cov.reshape(B, h, w, 6), rows.to(torch.int32).reshape(B, h, w))
