"""Train-time image augmentation of the LAW / CoIRL-AD release: photometric
distortion and GridMask, as tensor ops drawn from torch's RNG.

Photometric distortion (the release's ``PhotoMetricDistortionMultiViewImage``, a pipeline
transform on float images in 0-255 before normalisation). Seven on/off switches, each
True with probability 0.5, are drawn once per *sample* and shared by its 6 views and by
all its frames (T, T-3, past frames: the release seeds them from one ``aug_random_int``);
the magnitudes are drawn per view and per frame. In order:

1. brightness: ``x += U(-32, 32)`` (switch 0);
2. contrast before the HSV part when switch 1 is True: ``x *= U(0.5, 1.5)`` (switch 2);
3. RGB -> HSV (OpenCV's float formulas, hue in degrees [0, 360), always done);
4. saturation: ``S *= U(0.5, 1.5)`` (switch 3);
5. hue: ``H += U(-18, 18)`` degrees, wrapped into [0, 360] (switch 4);
6. HSV -> RGB;
7. contrast after the HSV part when switch 1 is False: ``x *= U(0.5, 1.5)`` (switch 5);
8. channel swap: a random permutation of the 3 channels (switch 6).

Nothing is clipped, as in the release (values may leave 0-255 before normalisation).
torchvision's ``ColorJitter`` / ``adjust_*`` are different operations (multiplicative
brightness, contrast and saturation blended with the grey image, outputs clamped to
[0, 1]), so only the channel swap uses torchvision (``permute_channels``).

GridMask (the release's ``GridMask(True, True, rotate=1, offset=False, ratio=0.5, mode=1,
prob=0.7)``, applied in the detector's ``extract_img_feat`` on the normalised tensor,
training only). With probability ``prob`` one mask is drawn per backbone call and
multiplies every image of that call (at the release's 1 sample per GPU: the 6 views of a
frame). A cell size ``d ~ U{2..H-1}`` and offsets ``st_h, st_w ~ U{0..d-1}`` place stripes
of width ``l = min(max(int(d * ratio + 0.5), 1), d - 1)`` on a 1.5x canvas, cropped
centrally; ``mode=1`` keeps the stripes and zeroes the ``(d-l) x (d-l)`` squares between
them (about 25% of the image at ratio 0.5). ``rotate=1`` draws the angle 0 in the release,
so no rotation is implemented; ``offset=False`` fills with 0 (the mean colour after
normalisation).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor
from torchvision.transforms.v2 import functional as TF
from coirl.config import UserError

N_SWITCHES = 7
_FLT_EPSILON = float(torch.finfo(torch.float32).eps)


def _uniform(low: float, high: float, n: int, generator: torch.Generator | None) -> Tensor:
    """``[n]`` float32 draws from U[low, high)."""
    return low + (high - low) * torch.rand(n, generator=generator)


def rgb_to_hsv(x: Tensor) -> Tensor:
    """OpenCV's float RGB -> HSV (``cv2.COLOR_RGB2HSV`` on float32), unclipped.

    ``x [..., 3, H, W]`` (any scale) -> ``[..., 3, H, W]`` = (hue in degrees [0, 360),
    saturation ``(max - min) / |max|``, value ``max``)."""
    r, g, b = x.unbind(-3)
    v = x.amax(-3)
    diff = v - x.amin(-3)
    s = diff / (v.abs() + _FLT_EPSILON)
    k = 60.0 / (diff + _FLT_EPSILON)
    h = torch.where(v == r, (g - b) * k, torch.where(v == g, (b - r) * k + 120.0, (r - g) * k + 240.0))
    h = torch.where(h < 0, h + 360.0, h)
    return torch.stack([h, s, v], dim=-3)


def hsv_to_rgb(hsv: Tensor) -> Tensor:
    """OpenCV's float HSV -> RGB (inverse of :func:`rgb_to_hsv`), unclipped.

    ``hsv [..., 3, H, W]`` (hue in degrees, any real value: wrapped modulo 360) -> RGB.
    OpenCV picks ``v - v*s*c`` per hue sector with ``c`` in {0, 1, f, 1 - f}; the closed
    form ``c = clamp(min(k, 4 - k), 0, 1)``, ``k = (n + h / 60) mod 6`` (n = 5, 3, 1 for
    R, G, B) selects the same terms without a table."""
    h, s, v = hsv.unbind(-3)
    h6 = torch.remainder(h * (6.0 / 360.0), 6.0)
    vs = v * s
    out = []
    for n in (5.0, 3.0, 1.0):
        k = torch.remainder(h6 + n, 6.0)
        out.append(v - vs * torch.minimum(k, 4.0 - k).clamp_(0.0, 1.0))
    return torch.stack(out, dim=-3)


@dataclass(frozen=True)
class PhotometricDistortion:
    """The release's photometric distortion (module docstring), defaults = the release's.

    ``draw_switches() -> [7] bool`` once per sample; ``__call__(views [V, 3, H, W] float
    RGB 0-255, switches) -> [V, 3, H, W]`` with magnitudes drawn per view.
    """

    brightness_delta: float = 32.0
    contrast_range: tuple[float, float] = (0.5, 1.5)
    saturation_range: tuple[float, float] = (0.5, 1.5)
    hue_delta: float = 18.0

    def draw_switches(self, generator: torch.Generator | None = None) -> Tensor:
        """``[7]`` bool, each True with probability 0.5 (meaning: module docstring)."""
        return torch.randint(0, 2, (N_SWITCHES,), generator=generator).bool()

    def __call__(self, views: Tensor, switches: Tensor, generator: torch.Generator | None = None) -> Tensor:
        if views.dim() != 4 or views.shape[1] != 3:
            raise ValueError(f"PhotometricDistortion: views must be [V, 3, H, W], got {tuple(views.shape)}")
        n = views.shape[0]
        sw = [bool(s) for s in switches.tolist()]
        lo, hi = self.contrast_range
        x = views.float()
        if sw[0]:
            x = x + _uniform(-self.brightness_delta, self.brightness_delta, n, generator).view(n, 1, 1, 1)
        contrast_first = sw[1]
        if contrast_first and sw[2]:
            x = x * _uniform(lo, hi, n, generator).view(n, 1, 1, 1)
        h, s, v = rgb_to_hsv(x).unbind(-3)
        if sw[3]:
            s = s * _uniform(*self.saturation_range, n, generator).view(n, 1, 1)
        if sw[4]:
            h = h + _uniform(-self.hue_delta, self.hue_delta, n, generator).view(n, 1, 1)
            h = torch.where(h > 360.0, h - 360.0, torch.where(h < 0, h + 360.0, h))
        x = hsv_to_rgb(torch.stack([h, s, v], dim=-3))
        if not contrast_first and sw[5]:
            x = x * _uniform(lo, hi, n, generator).view(n, 1, 1, 1)
        if sw[6]:
            x = torch.stack([TF.permute_channels(xi, torch.randperm(3, generator=generator).tolist()) for xi in x])
        return x


def _stripes(n: int, d: int, width: int, start: int) -> Tensor:
    """``[n]`` bool: the release's stripes ``[d*i + start, d*i + start + width)``, ``i < n // d``."""
    k = torch.arange(n) - start
    return (k >= 0) & (k % d < width) & (k // d < n // d)


def grid_mask_pattern(h: int, w: int, d: int, st_h: int, st_w: int, ratio: float = 0.5,
                      use_h: bool = True, use_w: bool = True, mode: int = 1) -> Tensor:
    """The release's GridMask for given draws: ``[h, w]`` float32, 1 = kept, 0 = zeroed."""
    hh, ww = int(1.5 * h), int(1.5 * w)
    width = min(max(int(d * ratio + 0.5), 1), d - 1)
    rows = _stripes(hh, d, width, st_h) if use_h else torch.zeros(hh, dtype=torch.bool)
    cols = _stripes(ww, d, width, st_w) if use_w else torch.zeros(ww, dtype=torch.bool)
    lines = rows[:, None] | cols[None, :]  # the release's zeros before ``mode``
    top, left = (hh - h) // 2, (ww - w) // 2
    keep = lines if mode == 1 else ~lines
    return keep[top:top + h, left:left + w].float()


@dataclass(frozen=True)
class GridMask:
    """The release's GridMask (module docstring); ``prob`` = chance that a mask is applied.

    ``draw(h, w) -> [h, w]`` float mask, or None (not applied this time).
    """

    prob: float = 0.7
    ratio: float = 0.5
    use_h: bool = True
    use_w: bool = True
    mode: int = 1

    def __post_init__(self) -> None:
        if not 0.0 <= self.prob <= 1.0:
            raise UserError(f"--data.grid_mask_prob must be in [0, 1], got {self.prob}")
        if self.mode not in (0, 1):
            raise ValueError(f"GridMask: mode must be 0 or 1, got {self.mode}")

    def draw(self, h: int, w: int, generator: torch.Generator | None = None) -> Tensor | None:
        if h < 3:
            raise ValueError(f"GridMask: image height must be >= 3 (cell size drawn from 2..H-1), got {h}")
        if float(torch.rand((), generator=generator)) > self.prob:
            return None
        d = int(torch.randint(2, h, (), generator=generator))
        st_h, st_w = (int(s) for s in torch.randint(0, d, (2,), generator=generator))
        return grid_mask_pattern(h, w, d, st_h, st_w, self.ratio, self.use_h, self.use_w, self.mode)
