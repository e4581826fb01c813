"""Perception: shared image encoder, PETR-style 3D position encoder, per-actor latent extractor.

REFERENCE section 1 (LAW): Swin-T last stage (768 ch, stride 32) -> Linear 768->256,
no FPN; PETR 3D position embedding (64 LID depth bins, range 61.2 m, MLP 192->1024->256);
learned view queries (6 views x 6 queries) each decoded by its own 1-layer transformer
decoder attending only to that view's tokens, giving the latent state s [B, N_t=36, D=256].
Section 2 (CoIRL-AD): the encoder (backbone + projection) is shared between the actors;
each actor owns a :class:`LatentExtractor`.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import torch
import torchvision
from torch import Tensor, nn
from torchvision.ops import FrozenBatchNorm2d

BACKBONES: tuple[str, ...] = ("swin_t", "resnet18", "resnet34", "resnet50", "small_cnn")
_RESNET_CHANNELS = {"resnet18": 512, "resnet34": 512, "resnet50": 2048}


class _SwinTrunk(nn.Module):
    """torchvision Swin-T without its classifier: last stage + final LayerNorm.

    Keys ``features.*`` / ``norm.*`` match a torchvision ``swin_t`` state_dict.
    ``forward``: ``[N, 3, H, W] -> [N, 768, H/32, W/32]``.
    """

    out_channels = 768

    def __init__(self) -> None:
        super().__init__()
        net = torchvision.models.swin_t(weights=None)
        self.features = net.features
        self.norm = net.norm

    def forward(self, x: Tensor) -> Tensor:
        return self.norm(self.features(x)).permute(0, 3, 1, 2)


class _ResNetTrunk(nn.Module):
    """torchvision ResNet up to ``layer4`` (stride 32); keys match torchvision minus ``fc.*``."""

    def __init__(self, name: str, frozen_bn: bool) -> None:
        super().__init__()
        kwargs = {"norm_layer": FrozenBatchNorm2d} if frozen_bn else {}
        net = getattr(torchvision.models, name)(weights=None, **kwargs)
        for key in ("conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4"):
            setattr(self, key, getattr(net, key))
        self.out_channels = _RESNET_CHANNELS[name]

    def forward(self, x: Tensor) -> Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


class _SmallCNN(nn.Module):
    """Cheap CPU backbone: one stride-2 conv3x3-BN-ReLU block per entry of ``channels``.

    Total stride ``2 ** len(channels)`` (16 for the default 4 blocks).
    """

    def __init__(self, channels: tuple[int, ...], frozen_bn: bool) -> None:
        super().__init__()
        if len(channels) == 0:
            raise ValueError("ImageEncoder: small_cnn_channels must name at least one block")
        norm = FrozenBatchNorm2d if frozen_bn else nn.BatchNorm2d
        blocks: list[nn.Module] = []
        c_in = 3
        for c in channels:
            blocks += [nn.Conv2d(c_in, c, 3, stride=2, padding=1, bias=False), norm(c), nn.ReLU(inplace=True)]
            c_in = c
        self.body = nn.Sequential(*blocks)
        self.out_channels = int(channels[-1])

    def forward(self, x: Tensor) -> Tensor:
        return self.body(x)


def _load_backbone_weights(backbone: nn.Module, path: str) -> None:
    """Load a local state_dict (torchvision layout, classifier keys ignored) into ``backbone``."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"ImageEncoder: weights file {path!r} (option `weights`) does not exist")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise ValueError(f"ImageEncoder: weights file {path!r} does not hold a state_dict")
    cleaned: dict[str, Tensor] = {}
    for key, value in state.items():
        for prefix in ("module.", "backbone."):
            if key.startswith(prefix):
                key = key[len(prefix):]
        if key.startswith(("fc.", "head.")):  # classifier of the torchvision model
            continue
        cleaned[key] = value
    try:
        backbone.load_state_dict(cleaned, strict=True)
    except RuntimeError as err:
        raise RuntimeError(f"ImageEncoder: weights file {path!r} does not match the backbone: {err}") from err


class ImageEncoder(nn.Module):
    """Shared image encoder: backbone (last stage only) + Linear projection to ``embed_dims``.

    ``forward(img [B, V, 3, H, W]) -> (feats [B, V, h*w, D], (h, w))``.
    Backbones are built with random init (``weights=None``, no downloads); ``weights``
    optionally names a local state_dict loaded into the backbone.
    """

    def __init__(
        self,
        backbone: str = "small_cnn",
        embed_dims: int = 256,
        weights: str | None = None,
        small_cnn_channels: tuple[int, ...] = (16, 32, 64, 128),
        frozen_bn: bool = False,
    ) -> None:
        super().__init__()
        if backbone == "swin_t":
            self.backbone: nn.Module = _SwinTrunk()
        elif backbone in _RESNET_CHANNELS:
            self.backbone = _ResNetTrunk(backbone, frozen_bn)
        elif backbone == "small_cnn":
            self.backbone = _SmallCNN(tuple(small_cnn_channels), frozen_bn)
        else:
            raise ValueError(f"ImageEncoder: unknown backbone {backbone!r}; allowed: {', '.join(BACKBONES)}")
        if weights:
            _load_backbone_weights(self.backbone, weights)
        self.backbone_name = backbone
        self.embed_dims = embed_dims
        self.proj = nn.Linear(self.backbone.out_channels, embed_dims)

    def backbone_parameters(self) -> Iterator[nn.Parameter]:
        """Parameters of the backbone only (the projection is not included), for the lr multiplier."""
        return self.backbone.parameters()

    def forward(self, img: Tensor) -> tuple[Tensor, tuple[int, int]]:
        """``img [B, V, 3, H, W] -> feats [B, V, h*w, D], (h, w)``."""
        if img.dim() != 5 or img.shape[2] != 3:
            raise ValueError(f"ImageEncoder: img must be [B, V, 3, H, W], got {tuple(img.shape)}")
        b, v = img.shape[:2]
        x = self.backbone(img.flatten(0, 1))  # [B*V, C, h, w]
        h, w = x.shape[-2:]
        x = self.proj(x.flatten(2).transpose(1, 2))  # [B*V, h*w, D]
        return x.reshape(b, v, h * w, self.embed_dims), (int(h), int(w))


def _inverse_sigmoid(x: Tensor, eps: float = 1e-5) -> Tensor:
    x = x.clamp(0.0, 1.0)
    return torch.log(x.clamp(min=eps) / (1.0 - x).clamp(min=eps))


class PositionEncoder(nn.Module):
    """PETR 3D position embedding of image tokens.

    For every feature pixel, ``num_bins`` linearly-increasing (LID) depths in
    ``[depth_start, depth_range)`` are unprojected with ``inverse(lidar2img)`` to lidar xyz,
    normalised by the range box (``|x|, |y| <= depth_range``, ``|z| <= z_range``) to [0, 1],
    mapped by inverse-sigmoid, and embedded by an MLP ``3*num_bins -> 4*D -> D``.

    ``forward(lidar2img [B, V, 4, 4], hw, img_hw) -> [B, V, h*w, D]``.
    """

    def __init__(
        self,
        embed_dims: int = 256,
        num_bins: int = 64,
        depth_range: float = 61.2,
        depth_start: float = 1.0,
        z_range: float = 10.0,
    ) -> None:
        super().__init__()
        if num_bins < 1:
            raise ValueError(f"PositionEncoder: depth_bins must be >= 1, got {num_bins}")
        self.num_bins = num_bins
        index = torch.arange(num_bins, dtype=torch.float32)
        bin_size = (depth_range - depth_start) / (num_bins * (1 + num_bins))
        self.register_buffer("depths", depth_start + bin_size * index * (index + 1), persistent=False)
        self.register_buffer(
            "range_min", torch.tensor([-depth_range, -depth_range, -z_range]), persistent=False
        )
        self.register_buffer(
            "range_max", torch.tensor([depth_range, depth_range, z_range]), persistent=False
        )
        self.mlp = nn.Sequential(
            nn.Linear(3 * num_bins, 4 * embed_dims), nn.ReLU(inplace=True), nn.Linear(4 * embed_dims, embed_dims)
        )

    def coords3d(self, lidar2img: Tensor, hw: tuple[int, int], img_hw: tuple[int, int]) -> Tensor:
        """Normalised lidar coordinates of the frustum points: ``[B, V, h*w, num_bins, 3]`` in [0, 1]."""
        if lidar2img.shape[-2:] != (4, 4) or lidar2img.dim() != 4:
            raise ValueError(f"PositionEncoder: lidar2img must be [B, V, 4, 4], got {tuple(lidar2img.shape)}")
        h, w = hw
        img_h, img_w = img_hw
        dev = lidar2img.device
        u = (torch.arange(w, device=dev, dtype=torch.float32) + 0.5) * (img_w / w)
        v = (torch.arange(h, device=dev, dtype=torch.float32) + 0.5) * (img_h / h)
        vv, uu = torch.meshgrid(v, u, indexing="ij")  # [h, w]
        d = self.depths.to(dev)
        uu = uu.reshape(-1, 1) * d  # [hw, K]
        vv = vv.reshape(-1, 1) * d
        dd = d.expand_as(uu)
        pts = torch.stack([uu, vv, dd, torch.ones_like(dd)], dim=-1)  # [hw, K, 4]
        img2lidar = torch.linalg.inv(lidar2img.double()).float()  # [B, V, 4, 4]
        xyz = torch.einsum("bvij,pkj->bvpki", img2lidar[..., :3, :], pts)  # [B, V, hw, K, 3]
        return (xyz - self.range_min) / (self.range_max - self.range_min)

    def forward(self, lidar2img: Tensor, hw: tuple[int, int], img_hw: tuple[int, int]) -> Tensor:
        coords = _inverse_sigmoid(self.coords3d(lidar2img, hw, img_hw))  # [B, V, hw, K, 3]
        coords = coords.transpose(-1, -2).flatten(-2)  # [B, V, hw, 3*K]
        return self.mlp(coords)


def transformer_decoder(
    embed_dims: int, num_heads: int, ffn_dims: int, dropout: float, num_layers: int
) -> nn.TransformerDecoder:
    """``num_layers`` post-norm ``nn.TransformerDecoderLayer`` (batch_first, ReLU FFN)."""
    layer = nn.TransformerDecoderLayer(
        embed_dims, num_heads, dim_feedforward=ffn_dims, dropout=dropout, batch_first=True
    )
    return nn.TransformerDecoder(layer, num_layers=num_layers)


class LatentExtractor(nn.Module):
    """Per-actor latent state: learned view queries decoded per view from position-embedded tokens.

    The memory of view ``v``'s decoder is ``feats[:, v] + position_encoder(...)[:, v]``, so each
    view attends only to its own tokens.
    ``forward(feats [B, V, hw, D], hw, lidar2img [B, V, 4, 4], img_hw) -> tokens [B, V*Q, D]``.
    """

    def __init__(
        self,
        embed_dims: int = 256,
        num_views: int = 6,
        queries_per_view: int = 6,
        num_heads: int = 8,
        ffn_dims: int = 1024,
        dropout: float = 0.1,
        depth_bins: int = 64,
        depth_range: float = 61.2,
        num_layers: int = 1,
    ) -> None:
        super().__init__()
        self.num_views = num_views
        self.queries_per_view = queries_per_view
        self.position_encoder = PositionEncoder(embed_dims, depth_bins, depth_range)
        self.view_queries = nn.Parameter(torch.randn(num_views, queries_per_view, embed_dims) * 0.02)
        self.view_decoders = nn.ModuleList(
            transformer_decoder(embed_dims, num_heads, ffn_dims, dropout, num_layers) for _ in range(num_views)
        )

    @property
    def num_tokens(self) -> int:
        """N_t = V * Q."""
        return self.num_views * self.queries_per_view

    def forward(
        self, feats: Tensor, hw: tuple[int, int], lidar2img: Tensor, img_hw: tuple[int, int]
    ) -> Tensor:
        if feats.dim() != 4 or feats.shape[1] != self.num_views:
            raise ValueError(
                f"LatentExtractor: feats must be [B, V={self.num_views}, hw, D], got {tuple(feats.shape)}"
            )
        if lidar2img.shape[:2] != feats.shape[:2]:
            raise ValueError(
                f"LatentExtractor: lidar2img {tuple(lidar2img.shape)} does not match feats {tuple(feats.shape)}"
            )
        b = feats.shape[0]
        memory = feats + self.position_encoder(lidar2img, hw, img_hw)  # [B, V, hw, D]
        out = [
            dec(self.view_queries[v].unsqueeze(0).expand(b, -1, -1), memory[:, v])
            for v, dec in enumerate(self.view_decoders)
        ]
        return torch.cat(out, dim=1)  # [B, V*Q, D]
