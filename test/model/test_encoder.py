"""CSR encoder: configs and registries, shapes and normalisation, input building, checkpoints."""

from __future__ import annotations

import dataclasses
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from csr_ros.model import encoder as enc
from csr_ros.model.checkpoint import FORMAT, VERSION, CheckpointError, load_checkpoint, save_checkpoint
from csr_ros.model.encoder import (
    ARCHITECTURES,
    CONFIGS,
    IMAGENET_MEAN,
    IMAGENET_STD,
    CSREncoder,
    EncoderConfig,
    box_masks,
    get_config,
    make_input,
)

TINY = get_config("tiny")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture
def tiny_model() -> CSREncoder:
    torch.manual_seed(0)
    return CSREncoder(TINY).eval()


def _batch(b: int = 4, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, 5, TINY.image_size, TINY.image_size, generator=g)


# ------------------------------------------------------------------------------------------- registries


def test_named_configs() -> None:
    paper, fast = get_config("paper"), get_config("fast")
    assert (paper.image_size, paper.width, paper.feature_dim, paper.head_hidden, paper.embedding_dim) == (
        224,
        64,
        512,
        256,
        512,
    )
    assert (fast.image_size, fast.width) == (128, 32)
    assert (TINY.image_size, TINY.width) == (32, 8)
    assert all(c.in_channels == 5 and c.architecture == "resnet18" for c in (paper, fast, TINY))
    assert set(CONFIGS) >= {"paper", "fast", "tiny"}
    assert "resnet18" in ARCHITECTURES


def test_registry_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(enc, "CONFIGS", dict(CONFIGS))
    with pytest.raises(KeyError, match="unknown encoder config 'nope'.*paper"):
        enc.get_config("nope")
    enc.register_config(TINY)  # the same config again is fine
    other = dataclasses.replace(TINY, width=16)
    with pytest.raises(ValueError, match="already registered"):
        enc.register_config(other)
    enc.register_config(other, overwrite=True)
    assert enc.get_config("tiny").width == 16
    with pytest.raises(TypeError):
        enc.register_config({"name": "x"})  # type: ignore[arg-type]


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="width"):
        EncoderConfig("bad", width=0)
    with pytest.raises(ValueError, match="image_size"):
        EncoderConfig("bad", image_size=8)
    with pytest.raises(ValueError, match="feature_dim"):
        EncoderConfig("bad", feature_dim=2.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="name"):
        EncoderConfig("")
    with pytest.raises(ValueError, match="unknown keys"):
        EncoderConfig.from_dict({**TINY.to_dict(), "depth": 50})
    assert EncoderConfig.from_dict(TINY.to_dict()) == TINY
    with pytest.raises(ValueError, match="unknown architecture 'vit'"):
        CSREncoder(dataclasses.replace(TINY, architecture="vit"))


def test_architecture_registry_extends_without_touching_callers(monkeypatch: pytest.MonkeyPatch) -> None:
    class Flat(nn.Module):
        def __init__(self, cfg: EncoderConfig) -> None:
            super().__init__()
            self.conv = nn.Conv2d(cfg.in_channels, 7, 3, stride=4)
            self.out_channels = 7

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.conv(x).mean(dim=(2, 3))

    monkeypatch.setitem(ARCHITECTURES, "flat", Flat)
    model = CSREncoder(dataclasses.replace(TINY, name="tiny-flat", architecture="flat")).eval()
    out = model(_batch(3))
    assert out.shape == (3, TINY.embedding_dim)


# ---------------------------------------------------------------------------------------------- model


def test_shapes_and_l2_normalisation(tiny_model: CSREncoder) -> None:
    x = _batch(5)
    with torch.no_grad():
        z = tiny_model(x)
        f = tiny_model.features(x)
        f2, z2 = tiny_model.forward_both(x)
    assert z.shape == (5, TINY.embedding_dim) and z.dtype == torch.float32
    assert f.shape == (5, TINY.feature_dim)
    torch.testing.assert_close(z.norm(dim=1), torch.ones(5))
    assert torch.equal(f, f2) and torch.equal(z, z2)
    with pytest.raises(ValueError, match="32x32"):
        tiny_model(torch.zeros(1, 5, 40, 40))
    with pytest.raises(ValueError, match=r"\(B, 5, H, W\)"):
        tiny_model(torch.zeros(1, 3, 32, 32))


def test_paper_architecture_is_resnet18_with_5_channel_stem() -> None:
    with torch.device("meta"):
        model = CSREncoder(get_config("paper"))
    sd = model.state_dict()
    assert sd["backbone.conv1.weight"].shape == (64, 5, 7, 7)
    assert sd["backbone.layer4.1.conv2.weight"].shape == (512, 512, 3, 3)
    assert sd["fc.weight"].shape == (512, 512)
    assert sd["head.0.weight"].shape == (256, 512)
    assert sd["head.3.weight"].shape == (512, 256)
    assert isinstance(model.head[1], nn.BatchNorm1d)
    blocks = [k for k in sd if k.endswith(".conv1.weight") and ".layer" in k]
    assert len(blocks) == 8  # [2, 2, 2, 2] BasicBlocks
    n_backbone = sum(p.numel() for n, p in model.named_parameters() if n.startswith("backbone."))
    # torchvision's resnet18 has 11,176,512 parameters without fc; 2 more input channels add 2 * 64 * 49.
    assert n_backbone == 11_176_512 + 2 * 64 * 49


def test_kaiming_init_from_scratch(tiny_model: CSREncoder) -> None:
    w = tiny_model.backbone.conv1.weight
    fan_out = w.shape[0] * w.shape[2] * w.shape[3]
    assert abs(float(w.detach().std()) - (2.0 / fan_out) ** 0.5) < 0.3 * (2.0 / fan_out) ** 0.5
    assert torch.all(tiny_model.backbone.bn1.weight == 1)


def test_channels_last_and_bf16_autocast(tiny_model: CSREncoder) -> None:
    x = _batch(6)
    with torch.no_grad():
        ref = tiny_model(x)
        model = CSREncoder(TINY)
        model.load_state_dict(tiny_model.state_dict())
        model = model.to(memory_format=torch.channels_last).eval()
        cl = model(x.contiguous(memory_format=torch.channels_last))
        with torch.autocast("cpu", dtype=torch.bfloat16):
            z = model(x.contiguous(memory_format=torch.channels_last))
    torch.testing.assert_close(cl, ref, atol=1e-5, rtol=1e-4)
    assert z.dtype == torch.float32
    torch.testing.assert_close(z.norm(dim=1), torch.ones(6))
    assert float((z * ref).sum(dim=1).min()) > 0.9


def test_train_mode_backward(tiny_model: CSREncoder) -> None:
    tiny_model.train()
    loss = tiny_model(_batch(4)).sum()
    loss.backward()
    assert tiny_model.backbone.conv1.weight.grad is not None


# ---------------------------------------------------------------------------------------------- input


def test_masks_exact_for_integer_boxes_at_source_size() -> None:
    m = box_masks([[2, 3, 10, 7], [0, 0, 32, 32]], (32, 32), 32)
    expect = torch.zeros(32, 32)
    expect[3:7, 2:10] = 1
    assert torch.equal(m[0], expect)
    assert torch.equal(m[1], torch.ones(32, 32))


def test_masks_scaled_from_source_size_non_square() -> None:
    # Source 64 high x 128 wide -> 32 x 32: x scales by 1/4, y by 1/2.
    m = box_masks([[8, 6, 40, 14]], (64, 128), 32)
    expect = torch.zeros(32, 32)
    expect[3:7, 2:10] = 1
    assert torch.equal(m[0], expect)


def test_masks_pixel_centres_and_exclusive_edges() -> None:
    # Centres are at k + 0.5: x_min 2.4 takes pixel 2 (2.5 >= 2.4), x_min 2.6 does not; x_max 9.5 excludes
    # pixel 9 (9.5 < 9.5 is false), x_max 9.6 includes it.
    cols = box_masks([[2.4, 0, 9.5, 1], [2.6, 0, 9.6, 1]], (16, 16), 16)[:, 0]
    assert torch.nonzero(cols[0])[:, 0].tolist() == list(range(2, 9))
    assert torch.nonzero(cols[1])[:, 0].tolist() == list(range(3, 10))


def test_masks_tiny_box_gets_one_pixel_and_outside_parts_vanish() -> None:
    m = box_masks([[5.1, 5.2, 5.3, 5.4], [-5, -5, 4, 4], [28, 30, 40, 50]], (32, 32), 16)
    assert int(m[0].sum()) == 1 and m[0, 2, 2] == 1  # centre (5.2, 5.3) -> pixel 2 at scale 2
    expect = torch.zeros(16, 16)
    expect[0:2, 0:2] = 1
    assert torch.equal(m[1], expect)
    expect = torch.zeros(16, 16)
    expect[15:, 14:] = 1
    assert torch.equal(m[2], expect)


def test_make_input_rgb_normalisation_and_layout() -> None:
    image = np.zeros((32, 32, 3), np.uint8)
    image[..., 0], image[..., 1], image[..., 2] = 255, 0, 51
    x = make_input(image, [[0, 0, 4, 4]], [[4, 4, 8, 8]], 32)
    assert x.shape == (1, 5, 32, 32) and x.dtype == torch.float32
    for c, value in enumerate((1.0, 0.0, 0.2)):
        expect = (value - IMAGENET_MEAN[c]) / IMAGENET_STD[c]
        torch.testing.assert_close(x[0, c], torch.full((32, 32), expect))
    assert int(x[0, 3].sum()) == 16 and x[0, 3, 0, 0] == 1
    assert int(x[0, 4].sum()) == 16 and x[0, 4, 4, 4] == 1
    # A uniform image stays uniform through the resize.
    big = np.broadcast_to(image[:1, :1], (100, 60, 3)).copy()
    torch.testing.assert_close(make_input(big, [[0, 0, 4, 4]], [[4, 4, 8, 8]], 32)[0, :3], x[0, :3])


def test_make_input_one_image_equals_batch() -> None:
    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, (48, 40, 3), dtype=np.uint8)
    bi = np.array([[0, 0, 10, 10], [5, 5, 30, 40]], np.float32)
    bj = bi[::-1].copy()
    one = make_input(image, bi, bj, 32)
    batch = make_input(np.stack([image, image]), bi, bj, 32)
    assert torch.equal(one, batch)
    assert torch.equal(make_input(torch.from_numpy(image), bi, bj, 32), one)


def test_make_input_errors() -> None:
    image = np.zeros((32, 32, 3), np.uint8)
    box = [[0, 0, 4, 4]]
    with pytest.raises(ValueError, match="uint8"):
        make_input(image.astype(np.float32), box, box, 32)
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        make_input(np.zeros((32, 32), np.uint8), box, box, 32)
    with pytest.raises(ValueError, match="boxes_j has 2"):
        make_input(image, box, box * 2, 32)
    with pytest.raises(ValueError, match=r"boxes_i\[0\]"):
        make_input(image, [[4, 0, 4, 4]], box, 32)
    with pytest.raises(ValueError, match=r"boxes_j\[0\]"):
        make_input(image, box, [[0, 0, np.nan, 4]], 32)
    with pytest.raises(ValueError, match="2 images for 1"):
        make_input(np.stack([image, image]), box, box, 32)


# ----------------------------------------------------------------------------------------- checkpoints


def test_checkpoint_round_trip(tmp_path: Path, tiny_model: CSREncoder) -> None:
    # Running statistics must survive too: take the model through a train-mode pass first.
    tiny_model.train()
    with torch.no_grad():
        tiny_model(_batch(8, seed=3))
    tiny_model.eval()
    extra = {"steps": 10, "seeds": (1, 2), "loss": [0.5, 0.25], "note": "tiny"}
    path = save_checkpoint(tmp_path / "sub" / "scene.pt", tiny_model, TINY, extra)
    assert path.exists() and [p.name for p in path.parent.iterdir()] == ["scene.pt"]  # no temp left over
    model, config, loaded_extra = load_checkpoint(path)
    assert config == TINY and not model.training
    assert loaded_extra == {"steps": 10, "seeds": [1, 2], "loss": [0.5, 0.25], "note": "tiny"}
    x = _batch(4)
    with torch.no_grad():
        assert torch.equal(model(x), tiny_model(x))
        assert torch.equal(model.features(x), tiny_model.features(x))
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == FORMAT and raw["version"] == VERSION == 1
    assert raw["config"] == dataclasses.asdict(TINY)
    assert set(raw["state_dict"]) == set(tiny_model.state_dict())


def test_checkpoint_of_channels_last_model_loads_contiguous(tmp_path: Path, tiny_model: CSREncoder) -> None:
    model = tiny_model.to(memory_format=torch.channels_last)
    path = save_checkpoint(tmp_path / "a.pt", model, TINY)
    loaded, _, extra = load_checkpoint(path)
    assert extra == {}
    assert loaded.backbone.conv1.weight.is_contiguous()


def test_save_checkpoint_rejects_mismatch_and_bad_extra(tmp_path: Path, tiny_model: CSREncoder) -> None:
    other = dataclasses.replace(TINY, name="tiny2", width=16)
    with pytest.raises(ValueError, match="built with config"):
        save_checkpoint(tmp_path / "a.pt", tiny_model, other)
    foreign = nn.Linear(3, 3)
    with pytest.raises(ValueError, match="does not match config"):
        save_checkpoint(tmp_path / "a.pt", foreign, TINY)
    with pytest.raises(TypeError, match="JSON"):
        save_checkpoint(tmp_path / "a.pt", tiny_model, TINY, {"obj": object()})
    assert list(tmp_path.iterdir()) == []


def test_save_checkpoint_overwrites_atomically(tmp_path: Path, tiny_model: CSREncoder) -> None:
    path = tmp_path / "a.pt"
    save_checkpoint(path, tiny_model, TINY, {"v": 1})
    save_checkpoint(path, tiny_model, TINY, {"v": 2})
    assert load_checkpoint(path)[2] == {"v": 2}
    assert [p.name for p in tmp_path.iterdir()] == ["a.pt"]


def test_missing_checkpoint(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nothing.pt"):
        load_checkpoint(tmp_path / "nothing.pt")


def test_corrupt_and_truncated_checkpoints(tmp_path: Path, tiny_model: CSREncoder) -> None:
    good = save_checkpoint(tmp_path / "good.pt", tiny_model, TINY)
    data = good.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) // 2])
    (tmp_path / "junk.pt").write_bytes(np.random.default_rng(0).bytes(4096))
    (tmp_path / "empty.pt").write_bytes(b"")
    for name in ("trunc.pt", "junk.pt", "empty.pt"):
        with pytest.raises(CheckpointError, match=f"{name}.*corrupt, truncated or not a torch file"):
            load_checkpoint(tmp_path / name)
    with pytest.raises(CheckpointError, match="not a regular file"):
        load_checkpoint(tmp_path)
    assert issubclass(CheckpointError, ValueError)


def test_foreign_and_wrong_version_checkpoints(tmp_path: Path, tiny_model: CSREncoder) -> None:
    torch.save({"a": torch.zeros(2)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a csr_ros encoder checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    torch.save(tiny_model.state_dict(), tmp_path / "bare.pt")
    with pytest.raises(CheckpointError, match="not a csr_ros encoder checkpoint"):
        load_checkpoint(tmp_path / "bare.pt")
    payload = torch.load(save_checkpoint(tmp_path / "good.pt", tiny_model, TINY), weights_only=True)
    torch.save({**payload, "version": 2}, tmp_path / "v2.pt")
    with pytest.raises(CheckpointError, match="version 2 is not supported"):
        load_checkpoint(tmp_path / "v2.pt")
    torch.save({**payload, "config": {**payload["config"], "colour": 1}}, tmp_path / "cfg.pt")
    with pytest.raises(CheckpointError, match="invalid encoder config.*colour"):
        load_checkpoint(tmp_path / "cfg.pt")
    torch.save({**payload, "config": {**payload["config"], "architecture": "vit"}}, tmp_path / "arch.pt")
    with pytest.raises(CheckpointError, match="unknown architecture"):
        load_checkpoint(tmp_path / "arch.pt")


def test_mismatched_checkpoint(tmp_path: Path, tiny_model: CSREncoder) -> None:
    payload = torch.load(save_checkpoint(tmp_path / "good.pt", tiny_model, TINY), weights_only=True)
    wide = dataclasses.replace(TINY, width=16)
    torch.save({**payload, "config": wide.to_dict()}, tmp_path / "shape.pt")
    with pytest.raises(
        CheckpointError, match=r"backbone.conv1.weight has shape \(8, 5, 7, 7\), config needs"
    ):
        load_checkpoint(tmp_path / "shape.pt")
    state = dict(payload["state_dict"])
    del state["head.3.bias"]
    state["extra.weight"] = torch.zeros(1)
    torch.save({**payload, "state_dict": state}, tmp_path / "keys.pt")
    with pytest.raises(CheckpointError, match=r"missing keys \['head.3.bias'\].*unexpected keys"):
        load_checkpoint(tmp_path / "keys.pt")
    model, _, _ = load_checkpoint(tmp_path / "keys.pt", strict=False)
    assert torch.equal(model.head[0].weight, tiny_model.head[0].weight)


def _side_effect(path: str) -> None:
    Path(path).write_text("code ran")


class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self) -> tuple:
        return (_side_effect, (self.marker,))


def test_pickled_objects_are_refused(tmp_path: Path, tiny_model: CSREncoder) -> None:
    marker = tmp_path / "marker.txt"
    payload = torch.load(save_checkpoint(tmp_path / "good.pt", tiny_model, TINY), weights_only=True)
    torch.save({**payload, "extra": {"evil": _Evil(marker)}}, tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match="pickled objects, refused by weights_only"):
        load_checkpoint(tmp_path / "evil.pt")
    assert not marker.exists()
    with open(tmp_path / "plain.pkl", "wb") as fh:
        pickle.dump(_Evil(marker), fh, protocol=2)  # the protocol torch.save uses
    with pytest.raises(CheckpointError, match="pickled objects"):
        load_checkpoint(tmp_path / "plain.pkl")
    assert not marker.exists()


def test_half_storage_checkpoint_loads_as_float32(tmp_path: Path, tiny_model: CSREncoder) -> None:
    full = save_checkpoint(tmp_path / "full.pt", tiny_model, tiny_model.config)
    half = save_checkpoint(tmp_path / "half.pt", tiny_model, tiny_model.config, half=True)
    assert half.stat().st_size < 0.6 * full.stat().st_size
    model, _, _ = load_checkpoint(half)
    assert all(p.dtype == torch.float32 for p in model.parameters())
    x = _batch()
    with torch.no_grad():
        assert torch.allclose(model(x), tiny_model.eval()(x), atol=2e-3)


def test_shipped_checkpoints_load_with_weights_only() -> None:
    from csr_ros.model.checkpoint import read_checkpoint, shipped_checkpoint

    for kind in ("scene", "object"):
        path = shipped_checkpoint(kind)
        assert path.stat().st_size < 10_000_000
        model, config, extra = load_checkpoint(path)
        assert read_checkpoint(path)["config"] == config and extra["kind"] == kind
        x = torch.zeros(1, 5, config.image_size, config.image_size)
        x[:, 3:, 40:90, 60:120] = 1.0  # one box as both masks (a shared trunk refuses an empty mask)
        out = model(x)
        assert torch.allclose(out.norm(dim=1), torch.ones(1), atol=1e-4)
