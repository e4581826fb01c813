"""Perception: shared image encoder, PETR-style 3D position encoder, per-actor latent extractor.

LAW (the IL baseline): Swin-T last stage (768 ch, stride 32) -> Linear 768->256,
no FPN; PETR 3D position embedding (64 LID depth bins, range 61.2 m, MLP 192->1024->256);
learned view queries (6 views x 6 queries) each decoded by its own 1-layer transformer
decoder attending only to that view's tokens, giving the latent state s [B, N_t=36, D=256].
Section 2 (CoIRL-AD): the encoder (backbone + projection) is shared between the actors;
each actor owns a :class:`LatentExtractor`.

Temporal variant (ours: the release has no code for the paper's past-frame rows), early fusion: with
``in_frames = 1 + P`` the views of frames T, T-1..T-P are stacked on the channel axis
before the backbone, whose first convolution takes ``3 * in_frames`` channels
(:func:`inflate_first_conv`), so motion (ego speed) is visible to the first layer.

Pretrained weights (LAW and CoIRL-AD start Swin-T from ImageNet-1k):
``weights="imagenet"`` loads torchvision's ImageNet-1k weights of the backbone
(:data:`IMAGENET_WEIGHTS`), downloaded once into the torch hub cache
(``$TORCH_HOME/hub/checkpoints``, default ``~/.cache/torch/hub/checkpoints``); when they
are neither cached nor downloadable, :class:`BackboneWeightsError` says how to get them.
They expect RGB inputs normalised with the ImageNet mean / std, which is what the data
module feeds (and the release's ``img_norm_cfg``).
"""

from __future__ import annotations

import os
import re
import socket
from collections.abc import Iterator
from pathlib import Path

import torch
import torchvision
from torch import Tensor, nn
from torchvision.ops import FrozenBatchNorm2d
from coirl.config import UserError

BACKBONES: tuple[str, ...] = ("swin_t", "resnet18", "resnet34", "resnet50", "small_cnn")
_RESNET_CHANNELS = {"resnet18": 512, "resnet34": 512, "resnet50": 2048}
IMAGENET = "imagenet"
# torchvision's ImageNet-1k weights per backbone (V1 everywhere: the classic recipes)
IMAGENET_WEIGHTS: dict[str, str] = {
    "swin_t": "Swin_T_Weights.IMAGENET1K_V1",
    "resnet18": "ResNet18_Weights.IMAGENET1K_V1",
    "resnet34": "ResNet34_Weights.IMAGENET1K_V1",
    "resnet50": "ResNet50_Weights.IMAGENET1K_V1",
}
_DOWNLOAD_TIMEOUT_S = 30.0  # per socket operation, so an unreachable host fails instead of hanging


class BackboneWeightsError(FileNotFoundError):
    """The backbone's pretrained weights are not available; the message says how to get them
    (a ``FileNotFoundError``, so ``coirl`` prints it as one ``coirl: error:`` line)."""


def imagenet_weights_url(backbone: str) -> str:
    """Download address of torchvision's ImageNet-1k weights of ``backbone``."""
    if backbone not in IMAGENET_WEIGHTS:
        raise UserError(f"model.backbone_weights={IMAGENET}: no ImageNet weights for backbone {backbone!r} "
                         f"(available for {', '.join(IMAGENET_WEIGHTS)}); use model.backbone_weights null")
    return torchvision.models.get_weight(IMAGENET_WEIGHTS[backbone]).url


def imagenet_weights_file(backbone: str) -> Path:
    """Where torchvision keeps those weights: ``<torch.hub.get_dir()>/checkpoints/<file name>``."""
    return Path(torch.hub.get_dir()) / "checkpoints" / os.path.basename(imagenet_weights_url(backbone))


def _download(url: str, dst: Path) -> None:
    """``url`` -> ``dst`` (checked against the sha256 prefix in torchvision's file name)."""
    match = re.search(r"-([a-f0-9]*)\.", os.path.basename(url))
    dst.parent.mkdir(parents=True, exist_ok=True)
    previous = socket.getdefaulttimeout()
    socket.setdefaulttimeout(_DOWNLOAD_TIMEOUT_S)
    try:
        torch.hub.download_url_to_file(url, str(dst), hash_prefix=match.group(1) if match else None, progress=False)
    finally:
        socket.setdefaulttimeout(previous)


def fetch_imagenet_weights(backbone: str) -> Path:
    """The cached ImageNet-1k state_dict file of ``backbone``, downloaded on first use.

    Raises:
        BackboneWeightsError: not cached and the download failed (one line: the address,
            the cache path, the two command-line alternatives).
    """
    path = imagenet_weights_file(backbone)
    if path.is_file():
        return path
    url = imagenet_weights_url(backbone)
    try:
        _download(url, path)
    except (OSError, RuntimeError) as err:  # URLError / timeout / hash mismatch
        reason = " ".join(str(err).split()) or type(err).__name__
        raise BackboneWeightsError(
            f"model.backbone_weights={IMAGENET}: torchvision's ImageNet-1k weights for {backbone} "
            f"({IMAGENET_WEIGHTS[backbone]}) are not in the torch hub cache and could not be downloaded ({reason}). "
            f"Download {url} to {path} (the cache is $TORCH_HOME/hub, default ~/.cache/torch/hub), "
            f"or pass a local state dict with --model.backbone_weights /path/to/weights.pth, "
            f"or start from random weights with --model.backbone_weights null") from None
    return path


def resolve_backbone_weights(backbone: str, weights: str | None) -> str | None:
    """The local state_dict file ``weights`` stands for: None (random init), ``"imagenet"``
    (:func:`fetch_imagenet_weights`) or a path to a state_dict file.

    Raises:
        ValueError: ``"imagenet"`` for a backbone without ImageNet weights (small_cnn).
        BackboneWeightsError: ImageNet weights neither cached nor downloadable.
        FileNotFoundError: a path that does not exist.
    """
    if not weights:
        return None
    if weights == IMAGENET:
        return str(fetch_imagenet_weights(backbone))
    if not os.path.isfile(weights):
        raise FileNotFoundError(f"ImageEncoder: weights file {weights!r} (option `weights`, "
                                f"model.backbone_weights) does not exist; use {IMAGENET!r} or null")
    return weights


def inverse_4x4(m: Tensor) -> Tensor:
    """Inverse of 4 x 4 matrices ``[..., 4, 4]`` by the adjugate (Laplace expansion in 2 x 2
    minors): elementwise arithmetic only, so it exports to ONNX, which has no inverse operator.
    Same result as ``torch.linalg.inv`` to rounding for the well-conditioned lidar2img."""
    a = [[m[..., i, j] for j in range(4)] for i in range(4)]
    s0 = a[0][0] * a[1][1] - a[1][0] * a[0][1]
    s1 = a[0][0] * a[1][2] - a[1][0] * a[0][2]
    s2 = a[0][0] * a[1][3] - a[1][0] * a[0][3]
    s3 = a[0][1] * a[1][2] - a[1][1] * a[0][2]
    s4 = a[0][1] * a[1][3] - a[1][1] * a[0][3]
    s5 = a[0][2] * a[1][3] - a[1][2] * a[0][3]
    c5 = a[2][2] * a[3][3] - a[3][2] * a[2][3]
    c4 = a[2][1] * a[3][3] - a[3][1] * a[2][3]
    c3 = a[2][1] * a[3][2] - a[3][1] * a[2][2]
    c2 = a[2][0] * a[3][3] - a[3][0] * a[2][3]
    c1 = a[2][0] * a[3][2] - a[3][0] * a[2][2]
    c0 = a[2][0] * a[3][1] - a[3][0] * a[2][1]
    det = s0 * c5 - s1 * c4 + s2 * c3 + s3 * c2 - s4 * c1 + s5 * c0
    rows = [
        [a[1][1] * c5 - a[1][2] * c4 + a[1][3] * c3, -a[0][1] * c5 + a[0][2] * c4 - a[0][3] * c3,
         a[3][1] * s5 - a[3][2] * s4 + a[3][3] * s3, -a[2][1] * s5 + a[2][2] * s4 - a[2][3] * s3],
        [-a[1][0] * c5 + a[1][2] * c2 - a[1][3] * c1, a[0][0] * c5 - a[0][2] * c2 + a[0][3] * c1,
         -a[3][0] * s5 + a[3][2] * s2 - a[3][3] * s1, a[2][0] * s5 - a[2][2] * s2 + a[2][3] * s1],
        [a[1][0] * c4 - a[1][1] * c2 + a[1][3] * c0, -a[0][0] * c4 + a[0][1] * c2 - a[0][3] * c0,
         a[3][0] * s4 - a[3][1] * s2 + a[3][3] * s0, -a[2][0] * s4 + a[2][1] * s2 - a[2][3] * s0],
        [-a[1][0] * c3 + a[1][1] * c1 - a[1][2] * c0, a[0][0] * c3 - a[0][1] * c1 + a[0][2] * c0,
         -a[3][0] * s3 + a[3][1] * s1 - a[3][2] * s0, a[2][0] * s3 - a[2][1] * s1 + a[2][2] * s0],
    ]
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2) / det[..., None, None]


class _SwinTrunk(nn.Module):
    """torchvision Swin-T without its classifier: last stage + final LayerNorm.

    Keys ``features.*`` / ``norm.*`` match a torchvision ``swin_t`` state_dict.
    ``forward``: ``[N, 3, H, W] -> [N, 768, H/32, W/32]``.

    Regularisation: ``dropout`` after the attention projection and in the MLP (torchvision's
    ``dropout``) and, when > 0, after the patch embedding (mmaction's ``pos_drop``): together the
    places of the releases' ``drop_rate`` (0.2); ``drop_path`` the stochastic depth over the 12
    blocks (releases 0.1; torchvision's ``swin_t`` 0.2, the default here).
    """

    out_channels = 768

    def __init__(self, dropout: float = 0.0, drop_path: float = 0.2) -> None:
        super().__init__()
        from torchvision.models.swin_transformer import SwinTransformer

        net = SwinTransformer(patch_size=[4, 4], embed_dim=96, depths=[2, 2, 6, 2], num_heads=[3, 6, 12, 24],
                              window_size=[7, 7], stochastic_depth_prob=drop_path, dropout=dropout)  # = swin_t
        if dropout > 0:
            net.features[0].append(nn.Dropout(dropout))  # no parameter: the state-dict keys are swin_t's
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


def inflate_first_conv(conv: nn.Conv2d, in_frames: int, zero_past: bool) -> nn.Conv2d:
    """``conv`` (3 input channels) widened to ``3 * in_frames``: channels 0..2 keep its weights
    (frame T), the past frames' channels are zero (``zero_past``, keeps a loaded model's
    single-frame behaviour at the start) or drawn with the same std as the existing weights."""
    if conv.in_channels != 3:
        raise ValueError(f"ImageEncoder: first convolution has {conv.in_channels} input channels, expected 3")
    if in_frames == 1:
        return conv
    new = nn.Conv2d(3 * in_frames, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
                    conv.dilation, conv.groups, conv.bias is not None, conv.padding_mode)
    with torch.no_grad():
        w = conv.weight
        past = [torch.zeros_like(w) if zero_past else torch.randn_like(w) * w.std() for _ in range(in_frames - 1)]
        new.weight.copy_(torch.cat([w, *past], dim=1))
        if conv.bias is not None:
            new.bias.copy_(conv.bias)
    return new


def _first_conv_owner(backbone: nn.Module) -> tuple[nn.Module, str]:
    """(parent module, attribute name) of the backbone's image-facing convolution."""
    if isinstance(backbone, _SwinTrunk):
        return backbone.features[0], "0"  # patch embedding Conv2d(3, 96, 4, 4)
    if isinstance(backbone, _ResNetTrunk):
        return backbone, "conv1"
    return backbone.body, "0"


def _load_backbone_weights(backbone: nn.Module, path: str) -> None:
    """Load a local state_dict (torchvision layout, classifier keys ignored) into ``backbone``."""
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
    ``dropout`` / ``drop_path``: Swin-T's regularisation (:class:`_SwinTrunk`; ignored by the
    other backbones). ``weights``: None (random init, no downloads), ``"imagenet"`` (torchvision's ImageNet-1k
    weights from the torch hub cache, downloaded once) or a local state_dict file
    (:func:`resolve_backbone_weights`). Loaded weights are kept for frame T when early
    fusion widens the first convolution; the past frames' channels start at zero.
    """

    def __init__(
        self,
        backbone: str = "small_cnn",
        embed_dims: int = 256,
        weights: str | None = None,
        small_cnn_channels: tuple[int, ...] = (16, 32, 64, 128),
        frozen_bn: bool = False,
        in_frames: int = 1,
        dropout: float = 0.0,
        drop_path: float = 0.2,
    ) -> None:
        super().__init__()
        if in_frames < 1:
            raise ValueError(f"ImageEncoder: in_frames must be >= 1, got {in_frames}")
        if backbone not in BACKBONES:
            raise UserError(f"ImageEncoder: unknown backbone {backbone!r}; allowed: {', '.join(BACKBONES)}")
        path = resolve_backbone_weights(backbone, weights)  # before the (slow) build: errors come first
        if backbone == "swin_t":
            self.backbone: nn.Module = _SwinTrunk(dropout, drop_path)
        elif backbone in _RESNET_CHANNELS:
            self.backbone = _ResNetTrunk(backbone, frozen_bn)
        else:
            self.backbone = _SmallCNN(tuple(small_cnn_channels), frozen_bn)
        if path is not None:
            _load_backbone_weights(self.backbone, path)
        owner, attr = _first_conv_owner(self.backbone)
        setattr(owner, attr, inflate_first_conv(getattr(owner, attr), in_frames, zero_past=path is not None))
        self.in_frames = in_frames
        self.backbone_name = backbone
        self.embed_dims = embed_dims
        self.proj = nn.Linear(self.backbone.out_channels, embed_dims)

    def backbone_parameters(self) -> Iterator[nn.Parameter]:
        """Parameters of the backbone only (the projection is not included), for the lr multiplier."""
        return self.backbone.parameters()

    def forward(self, img: Tensor, img_past: Tensor | None = None) -> tuple[Tensor, tuple[int, int]]:
        """``img [B, V, 3, H, W]`` (+ ``img_past [B, P, V, 3, H, W]`` when ``in_frames = 1 + P``)
        ``-> feats [B, V, h*w, D], (h, w)``."""
        if img.dim() != 5 or img.shape[2] != 3:
            raise ValueError(f"ImageEncoder: img must be [B, V, 3, H, W], got {tuple(img.shape)}")
        b, v = img.shape[:2]
        if self.in_frames > 1:
            p = self.in_frames - 1
            if img_past is None or img_past.shape[:3] != (b, p, v) or img_past.shape[3:] != img.shape[2:]:
                got = None if img_past is None else tuple(img_past.shape)
                raise ValueError(f"ImageEncoder: {p} past frame(s) stacked early need img_past "
                                 f"[B={b}, P={p}, V={v}, 3, H, W], got {got} (set data.num_past_frames={p})")
            motion = img_past - img.unsqueeze(1)  # frame differences: a first-layer motion cue at init
            img = torch.cat([img, motion.transpose(1, 2).flatten(2, 3)], dim=2)  # [B, V, 3(1+P), H, W]
        elif img_past is not None:
            raise ValueError("ImageEncoder: img_past given to a single-frame encoder (in_frames=1)")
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
        d_xy = d.clamp_min(1e-5)  # the releases scale u, v by max(d, 1e-5): a depth-0 bin keeps its ray
        uu = uu.reshape(-1, 1) * d_xy  # [hw, K]
        vv = vv.reshape(-1, 1) * d_xy
        dd = d.expand_as(uu)
        pts = torch.stack([uu, vv, dd, torch.ones_like(dd)], dim=-1)  # [hw, K, 4]
        if torch.compiler.is_exporting():  # coirl export: ONNX has no matrix inverse
            img2lidar = inverse_4x4(lidar2img.double()).float()
        else:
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


class QueryDecoderLayer(nn.Module):
    """One post-norm decoder layer of DETR / PETR's transformer.

    The learned queries are *positional* embeddings (``query_pos``): they are added to the
    attention queries and keys, while the content stream ``tgt`` starts at zero
    (:func:`decode_queries`). In cross-attention the keys are ``memory + memory_pos`` and the
    values ``memory`` alone. So what a query reads is image (or token) content, not a copy of
    its own constant embedding or of the sample-independent 3D position embedding.
    (``nn.TransformerDecoderLayer`` with the queries as ``tgt`` and ``memory + pos`` as memory
    keeps both constants in the residual stream; the tokens then barely depend on the image,
    measured: std across samples 0.01 of the token scale 1.)

    ``forward(tgt [N, Q, D], query_pos [N, Q, D], memory [N, M, D], memory_pos [N, M, D] | None,
    memory_mask [N, M] bool | None) -> [N, Q, D]``; ``memory_mask`` True where a memory entry is
    padding (a set of agents padded per batch), which no query reads.
    """

    def __init__(self, embed_dims: int, num_heads: int, ffn_dims: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(embed_dims, num_heads, dropout=dropout, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(embed_dims, num_heads, dropout=dropout, batch_first=True)
        self.ffn = nn.Sequential(nn.Linear(embed_dims, ffn_dims), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                 nn.Linear(ffn_dims, embed_dims))
        self.norms = nn.ModuleList(nn.LayerNorm(embed_dims) for _ in range(3))
        self.dropouts = nn.ModuleList(nn.Dropout(dropout) for _ in range(3))

    def forward(self, tgt: Tensor, query_pos: Tensor, memory: Tensor, memory_pos: Tensor | None = None,
                memory_mask: Tensor | None = None) -> Tensor:
        q = tgt + query_pos
        tgt = self.norms[0](tgt + self.dropouts[0](self.self_attn(q, q, tgt, need_weights=False)[0]))
        key = memory if memory_pos is None else memory + memory_pos
        read = self.cross_attn(tgt + query_pos, key, memory, key_padding_mask=memory_mask, need_weights=False)[0]
        tgt = self.norms[1](tgt + self.dropouts[1](read))
        return self.norms[2](tgt + self.dropouts[2](self.ffn(tgt)))


def query_decoder(embed_dims: int, num_heads: int, ffn_dims: int, dropout: float, num_layers: int) -> nn.ModuleList:
    """``num_layers`` :class:`QueryDecoderLayer` (run them with :func:`decode_queries`)."""
    return nn.ModuleList(QueryDecoderLayer(embed_dims, num_heads, ffn_dims, dropout) for _ in range(num_layers))


def decode_queries(layers: nn.ModuleList, queries: Tensor, memory: Tensor, memory_pos: Tensor | None = None,
                   content_from_queries: bool = False, memory_mask: Tensor | None = None) -> Tensor:
    """Learned ``queries [Q, D]`` read ``memory [N, M, D]`` through ``layers``: ``-> [N, Q, D]``
    (``memory_mask [N, M]``: True for padding entries, see :class:`QueryDecoderLayer`).

    The queries are positional embeddings (DETR / PETR). The content stream starts from
    zero (default: what a query outputs is what it read), or from the queries themselves
    (``content_from_queries``: each output keeps its query's identity in the residual
    stream, as LAW's waypoint decoder does with the waypoint queries as ``tgt``).
    """
    query_pos = queries.unsqueeze(0).expand(memory.shape[0], -1, -1)
    tgt = query_pos if content_from_queries else torch.zeros_like(query_pos)
    for layer in layers:
        tgt = layer(tgt, query_pos, memory, memory_pos, memory_mask)
    return tgt


DECODERS: tuple[str, ...] = ("release", "detr")


def release_decoder(embed_dims: int, num_heads: int, ffn_dims: int, dropout: float, num_layers: int = 1,
                    copies: int = 1) -> nn.ModuleList:
    """``copies`` :func:`transformer_decoder` of ``num_layers`` layers, all deep copies of ONE layer,
    so they start from identical weights (the releases build their view decoders so)."""
    layer = nn.TransformerDecoderLayer(embed_dims, num_heads, dim_feedforward=ffn_dims, dropout=dropout, batch_first=True)
    return nn.ModuleList(nn.TransformerDecoder(layer, num_layers=num_layers) for _ in range(copies))


class LatentExtractor(nn.Module):
    """Per-actor latent state: learned view queries decoded per view from position-embedded tokens.

    View ``v``'s decoder reads only that view's tokens. Two forms (``decoder``):

    - ``"release"`` (LAW's and CoIRL-AD's releases, ``waypoint_query_decoder.py``): one post-norm
      ``nn.TransformerDecoder`` layer per view, the six deep copies of one layer (identical
      initial weights); tgt = the view queries themselves (drawn ``randn``, std 1), memory =
      ``feats + pos`` as keys and values.
    - ``"detr"`` (ours, :class:`QueryDecoderLayer`): the content starts at zero, the queries are
      positions added to q and k, keys ``feats + pos`` and values ``feats``; view queries x 0.02,
      six independently drawn decoders. Measured on the synthetic world the release's form kept
      the sample-independent queries and positions in the residual stream (token std across
      samples 0.01 of the token scale with a random small CNN).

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
        decoder: str = "detr",
        depth_start: float = 1.0,
    ) -> None:
        super().__init__()
        if decoder not in DECODERS:
            raise ValueError(f"LatentExtractor: decoder {decoder!r} is not one of {', '.join(DECODERS)}")
        self.num_views = num_views
        self.queries_per_view = queries_per_view
        self.decoder = decoder
        self.position_encoder = PositionEncoder(embed_dims, depth_bins, depth_range, depth_start=depth_start)
        if decoder == "release":
            self.view_queries = nn.Parameter(torch.randn(num_views, queries_per_view, embed_dims))
            self.view_decoders = release_decoder(embed_dims, num_heads, ffn_dims, dropout, num_layers, num_views)
        else:
            self.view_queries = nn.Parameter(torch.randn(num_views, queries_per_view, embed_dims) * 0.02)
            self.view_decoders = nn.ModuleList(
                query_decoder(embed_dims, num_heads, ffn_dims, dropout, num_layers) for _ in range(num_views)
            )

    @property
    def num_tokens(self) -> int:
        """N_t = V * Q."""
        return self.num_views * self.queries_per_view

    @staticmethod
    def exchange_names() -> tuple[str, ...]:
        """Its submodules the competition exchanges between the actors (the release's)."""
        return ("view_queries", "view_decoders", "position_encoder")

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
        pos = self.position_encoder(lidar2img, hw, img_hw)  # [B, V, hw, D]
        if self.decoder == "release":
            b = feats.shape[0]
            out = [dec(self.view_queries[v].unsqueeze(0).expand(b, -1, -1), feats[:, v] + pos[:, v])
                   for v, dec in enumerate(self.view_decoders)]
        else:
            out = [decode_queries(layers, self.view_queries[v], feats[:, v], pos[:, v])
                   for v, layers in enumerate(self.view_decoders)]
        return torch.cat(out, dim=1)  # [B, V*Q, D]
