"""model.backbone_weights: ImageNet weights from the torch hub cache, local files, the offline error."""

from __future__ import annotations

import socket
import urllib.error
from pathlib import Path

import pytest
import torch
import torchvision
from jsonargparse import Namespace

from coirl.lightning_cli import check_inputs as _check_inputs
from coirl.cli import run as main
from coirl.model import perception
from coirl.model.perception import (BackboneWeightsError, ImageEncoder, imagenet_weights_file,
                                    resolve_backbone_weights)
from tests.conftest import REPO

D = 16


@pytest.fixture
def hub(tmp_path, monkeypatch) -> Path:
    """An empty torch hub cache (``$TORCH_HOME/hub``); downloads fail as offline."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))

    def offline(url: str, dst: Path) -> None:
        raise urllib.error.URLError("[Errno -2] Name or service not known")

    monkeypatch.setattr(perception, "_download", offline)
    return tmp_path / "torch" / "hub"


def _cache(net: torch.nn.Module, backbone: str) -> Path:
    """Put ``net``'s state_dict where torchvision caches ``backbone``'s ImageNet weights."""
    path = imagenet_weights_file(backbone)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(net.state_dict(), path)
    return path


def test_cache_path_follows_torch_home(hub):
    assert imagenet_weights_file("swin_t") == hub / "checkpoints" / "swin_t-704ceda3.pth"
    assert imagenet_weights_file("resnet18") == hub / "checkpoints" / "resnet18-f37072fd.pth"
    with pytest.raises(ValueError, match="no ImageNet weights for backbone 'small_cnn'"):
        resolve_backbone_weights("small_cnn", "imagenet")


def test_cached_imagenet_weights_load_without_network(hub):
    torch.manual_seed(0)
    net = torchvision.models.resnet18(weights=None)
    _cache(net, "resnet18")
    enc = ImageEncoder("resnet18", D, weights="imagenet")
    assert torch.equal(enc.backbone.conv1.weight, net.conv1.weight)
    assert torch.equal(enc.backbone.layer4[1].bn2.running_mean, net.layer4[1].bn2.running_mean)
    # early fusion keeps the loaded weights for frame T, the past frame's channels start at zero
    fused = ImageEncoder("resnet18", D, weights="imagenet", in_frames=2)
    assert fused.backbone.conv1.in_channels == 6
    assert torch.equal(fused.backbone.conv1.weight[:, :3], net.conv1.weight)
    assert not fused.backbone.conv1.weight[:, 3:].any()


def test_cached_swin_t_weights_load_into_the_trunk(hub):
    with torch.device("meta"):  # torchvision's swin_t layout without its slow initialisation
        layout = torchvision.models.swin_t(weights=None).state_dict()
    gen = torch.Generator().manual_seed(1)
    state = {k: torch.randn(v.shape, generator=gen) if v.is_floating_point() else torch.zeros(v.shape, dtype=v.dtype)
             for k, v in layout.items()}  # head.* included: dropped when loading
    path = imagenet_weights_file("swin_t")
    path.parent.mkdir(parents=True)
    torch.save(state, path)
    enc = ImageEncoder("swin_t", D, weights="imagenet", in_frames=2)
    patch = enc.backbone.features[0][0]
    assert patch.in_channels == 6 and torch.equal(patch.weight[:, :3], state["features.0.0.weight"])
    assert not patch.weight[:, 3:].any()
    assert torch.equal(enc.backbone.norm.weight, state["norm.weight"])


def test_offline_without_cache_is_a_clear_error_not_random_weights(hub):
    with pytest.raises(BackboneWeightsError) as err:
        ImageEncoder("swin_t", D, weights="imagenet")
    msg = str(err.value)
    assert isinstance(err.value, FileNotFoundError) and "\n" not in msg
    for needle in ("https://download.pytorch.org/models/swin_t-704ceda3.pth",
                   str(hub / "checkpoints" / "swin_t-704ceda3.pth"), "--model.backbone_weights null",
                   "--model.backbone_weights /path/to/weights.pth", "Name or service not known"):
        assert needle in msg


def test_download_goes_to_the_cache_once(hub, monkeypatch):
    calls = []

    def fake_download(url: str, dst: Path) -> None:
        calls.append(url)
        assert socket.getdefaulttimeout() is None  # the real one sets a timeout only inside
        dst.parent.mkdir(parents=True, exist_ok=True)
        torch.save(torchvision.models.resnet18(weights=None).state_dict(), dst)

    monkeypatch.setattr(perception, "_download", fake_download)
    first = resolve_backbone_weights("resnet18", "imagenet")
    second = resolve_backbone_weights("resnet18", "imagenet")
    assert first == second == str(hub / "checkpoints" / "resnet18-f37072fd.pth")
    assert calls == ["https://download.pytorch.org/models/resnet18-f37072fd.pth"]


def test_local_path_and_null(tmp_path):
    net = torchvision.models.resnet18(weights=None)
    torch.save({"state_dict": {f"module.{k}": v for k, v in net.state_dict().items()}}, tmp_path / "r18.pth")
    enc = ImageEncoder("resnet18", D, weights=str(tmp_path / "r18.pth"))
    assert torch.equal(enc.backbone.conv1.weight, net.conv1.weight)
    assert resolve_backbone_weights("swin_t", None) is None
    with pytest.raises(FileNotFoundError, match="model.backbone_weights"):
        resolve_backbone_weights("resnet18", str(tmp_path / "missing.pth"))


def test_cli_offline_is_one_error_line_before_any_data_work(hub, tmp_path, capsys):
    world = tmp_path / "world"  # synthesize: true would build it: the error must come first
    with pytest.raises(SystemExit) as exit_:
        main(["fit", "--config", str(REPO / "configs/coirl.yaml"), "--trainer.fast_dev_run=1",
              "--data.dataroot", str(world), "--trainer.default_root_dir", str(tmp_path / "runs")])
    assert exit_.value.code == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("coirl: error: model.backbone_weights=imagenet")
    assert "--model.backbone_weights null" in lines[0]
    assert not world.exists() and not (tmp_path / "runs").exists()


def test_checkpoint_runs_skip_the_pretrained_init(hub, tmp_path):
    ckpt = tmp_path / "last.ckpt"
    ckpt.write_bytes(b"")
    cfg = Namespace(ckpt_path=str(ckpt), model=Namespace(backbone="swin_t", backbone_weights="imagenet"), data=None)
    _check_inputs(cfg)  # offline, no cache: the checkpoint's weights replace the init anyway
    assert cfg.model.backbone_weights is None
    cfg.ckpt_path = None
    cfg.model.backbone_weights = "imagenet"
    with pytest.raises(BackboneWeightsError):
        _check_inputs(cfg)
