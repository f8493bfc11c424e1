"""MoCo v2 training: the loss falls on a learnable toy task, training resumes exactly, bad states fail."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from csr_ros.training.augment import ColorAugment, _shift_hue
from csr_ros.training.moco import EDGE, NODE, MocoTrainer, PairBatch, TrainConfig


def toy_sampler(rng: np.random.Generator, batch: int) -> PairBatch:
    """Positives: the same random colour-block image and boxes, the key shifted by 2 px, both augmented."""
    grid = rng.integers(0, 256, size=(batch, 4, 4, 3), dtype=np.uint8)
    images = np.repeat(np.repeat(grid, 12, axis=1), 12, axis=2)
    x0 = rng.uniform(0, 30, size=(batch, 2))
    boxes_i = np.hstack([x0, x0 + rng.uniform(8, 16, size=(batch, 2))]).astype(np.float32)
    x1 = rng.uniform(0, 30, size=(batch, 2))
    boxes_j = np.hstack([x1, x1 + rng.uniform(8, 16, size=(batch, 2))]).astype(np.float32)
    kind = np.where(np.arange(batch) % 2 == 0, NODE, EDGE)
    boxes_j[kind == NODE] = boxes_i[kind == NODE]
    shift = np.array([0, 2, 0, 2], np.float32)
    return PairBatch(
        images, boxes_i, boxes_j, np.roll(images, 2, axis=1), boxes_i + shift, boxes_j + shift, kind
    )


MILD_AUGMENT = {"brightness": 0.2, "contrast": 0.2, "saturation": 0.2, "hue": 0.05, "grayscale_p": 0.0}


def config(**overrides) -> TrainConfig:
    values = dict(
        encoder="tiny",
        steps=30,
        batch_size=32,
        queue_size=256,
        warmup_steps=10,
        bf16=False,
        log_every=10,
        checkpoint_every=10,
        lr=0.01,
        key_momentum=0.9,
        augment=MILD_AUGMENT,
    )
    values.update(overrides)
    return TrainConfig(**values)


def test_training_lowers_the_loss_on_a_toy_task() -> None:
    trainer = MocoTrainer(config(steps=150), toy_sampler, log=lambda s: None)
    held_out = toy_sampler(np.random.default_rng(123), 64)
    before, _ = trainer.evaluate(held_out)
    trainer.train()
    after, _ = trainer.evaluate(held_out)
    losses = trainer.losses
    assert len(losses) == 150 and all(np.isfinite(losses))
    assert np.mean(losses[-10:]) < np.mean(losses[:10]) - 0.5
    assert after < before - 0.3


def test_resume_is_exact(tmp_path: Path) -> None:
    straight = MocoTrainer(config(steps=6, warmup_steps=2), toy_sampler, log=lambda s: None)
    straight.train()
    interrupted = MocoTrainer(config(steps=6, warmup_steps=2), toy_sampler, log=lambda s: None)
    interrupted.train(tmp_path / "state.pt", stop_after=3)
    resumed = MocoTrainer.resume(tmp_path / "state.pt", toy_sampler, log=lambda s: None)
    assert resumed.step == 3
    resumed.train()
    assert resumed.losses == straight.losses
    for a, b in zip(resumed.query.state_dict().values(), straight.query.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert torch.equal(resumed.queues, straight.queues)


def test_state_is_weights_only_loadable_and_bad_states_fail(tmp_path: Path) -> None:
    trainer = MocoTrainer(config(steps=2), toy_sampler, log=lambda s: None)
    trainer.train(tmp_path / "s.pt")
    state = torch.load(tmp_path / "s.pt", weights_only=True)
    assert state["format"] == "csr_ros.moco_state" and state["step"] == 2
    with pytest.raises(FileNotFoundError, match="not found"):
        MocoTrainer.resume(tmp_path / "missing.pt", toy_sampler)
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="not a readable training state"):
        MocoTrainer.resume(tmp_path / "bad.pt", toy_sampler)
    torch.save({"format": "something"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a csr_ros MoCo training state"):
        MocoTrainer.resume(tmp_path / "other.pt", toy_sampler)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="kind"):
        TrainConfig(kind="both")
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=1)
    with pytest.raises(ValueError, match="unknown training options"):
        TrainConfig.from_dict({"stepz": 3})


def test_cosine_schedule() -> None:
    trainer = MocoTrainer(config(steps=102, warmup_steps=2, lr=0.03), toy_sampler, log=lambda s: None)
    assert trainer.learning_rate(0) == pytest.approx(0.015)
    assert trainer.learning_rate(2) == pytest.approx(0.03)
    assert trainer.learning_rate(52) == pytest.approx(0.015)
    assert trainer.learning_rate(102) == pytest.approx(0.0, abs=1e-12)


def test_augmentation_keeps_range_and_hue_rotation_properties() -> None:
    x = torch.rand(3, 3, 4, 4, generator=torch.Generator().manual_seed(1)) * 0.5 + 0.25
    zero, full = torch.zeros(3, 1, 1), torch.ones(3, 1, 1)
    assert torch.allclose(_shift_hue(x, zero), x, atol=1e-5)
    assert torch.allclose(_shift_hue(x, full), x, atol=1e-5)
    shifted = _shift_hue(x, torch.full((3, 1, 1), 0.1))
    luma = torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
    assert torch.allclose((shifted * luma).sum(1), (x * luma).sum(1), atol=1e-5)
    assert not torch.allclose(shifted, x, atol=1e-2)
    aug = ColorAugment()(torch.rand(8, 3, 16, 16), torch.Generator().manual_seed(0))
    assert aug.shape == (8, 3, 16, 16) and float(aug.min()) >= 0 and float(aug.max()) <= 1
    gray = ColorAugment(brightness=0, contrast=0, saturation=0, hue=0, grayscale_p=1.0)(
        torch.rand(2, 3, 4, 4)
    )
    assert torch.allclose(gray[:, 0], gray[:, 1]) and torch.allclose(gray[:, 1], gray[:, 2])
    with pytest.raises(ValueError):
        ColorAugment()(torch.rand(3, 4, 4))


def test_in_batch_negatives_mask_the_same_positive_and_the_other_kind() -> None:
    trainer = MocoTrainer(config(in_batch_negatives=True), toy_sampler, log=lambda s: None)
    q = torch.nn.functional.normalize(torch.randn(4, 8), dim=1)
    kind = torch.tensor([NODE, NODE, EDGE, NODE])
    logits = trainer._in_batch_logits(q, q, kind, np.array([5, 6, 7, 5]))
    valid = logits > -1e3
    # Only different positives of the same kind score: (0, 1), (1, 0), (1, 3), (3, 1).
    assert valid.nonzero().tolist() == [[0, 1], [1, 0], [1, 3], [3, 1]]
    trainer.train_step()  # and a step with them runs
    assert np.isfinite(trainer.losses[-1])


def test_init_from_starts_both_encoders_from_a_checkpoint(tmp_path: Path) -> None:
    from csr_ros.model.checkpoint import save_checkpoint

    source = MocoTrainer(config(seed=5), toy_sampler, log=lambda s: None)
    path = save_checkpoint(tmp_path / "start.pt", source.query.eval(), source.encoder_config)
    trainer = MocoTrainer(config(init_from=str(path)), toy_sampler, log=lambda s: None)
    params = zip(source.query.parameters(), trainer.query.parameters(), trainer.key.parameters(), strict=True)
    assert all(torch.equal(a, b) and torch.equal(b, c) for a, b, c in params)
    with pytest.raises(ValueError, match="init_from .* has other weights than 'fast'"):
        MocoTrainer(config(encoder="fast", init_from=str(path)), toy_sampler, log=lambda s: None)


def test_init_from_another_input_size_of_the_same_network(tmp_path: Path, monkeypatch) -> None:
    import dataclasses

    from csr_ros.model import encoder as enc
    from csr_ros.model.checkpoint import save_checkpoint

    monkeypatch.setattr(enc, "CONFIGS", dict(enc.CONFIGS))
    bigger = enc.register_config(dataclasses.replace(enc.get_config("tiny"), name="tiny48", image_size=48))
    assert bigger.same_weights_as(enc.get_config("tiny"))
    assert not bigger.same_weights_as(enc.get_config("fast"))
    assert enc.get_config("fast192").same_weights_as(enc.get_config("fast"))
    source = MocoTrainer(config(seed=5), toy_sampler, log=lambda s: None)
    path = save_checkpoint(tmp_path / "start.pt", source.query.eval(), source.encoder_config)
    trainer = MocoTrainer(config(encoder="tiny48", init_from=str(path)), toy_sampler, log=lambda s: None)
    assert trainer.encoder_config.image_size == 48
    pairs = zip(source.query.parameters(), trainer.query.parameters(), strict=True)
    assert all(torch.equal(a, b) for a, b in pairs)
    trainer.train_step()  # 48-px inputs
    assert np.isfinite(trainer.losses[-1])


def test_hard_negatives_score_only_their_own_rows() -> None:
    trainer = MocoTrainer(config(), toy_sampler, log=lambda s: None)
    batch = toy_sampler(np.random.default_rng(4), 8)
    batch.negative_images = batch.key_images[:3]
    batch.negative_boxes_i, batch.negative_boxes_j = batch.key_boxes_i[:3], batch.key_boxes_j[:3]
    q = torch.nn.functional.normalize(torch.randn(8, trainer.encoder_config.embedding_dim), dim=1)
    column = trainer._hard_negative_logits(q, batch)
    assert column.shape == (8, 1)
    assert (column[3:] == -1e4).all() and (column[:3].abs() <= 1.0 + 1e-5).all()
    one = toy_sampler(np.random.default_rng(5), 4)
    one.negative_images, one.negative_boxes_i, one.negative_boxes_j = (
        one.key_images[:1],
        one.key_boxes_i[:1],
        one.key_boxes_j[:1],
    )
    assert (trainer._hard_negative_logits(q[:4], one)[1:] == -1e4).all()
    trainer.sampler = lambda rng, n: batch
    trainer.train_step()  # a step with them runs
    assert np.isfinite(trainer.losses[-1])


def test_hard_negatives_raise_the_loss_when_they_equal_the_positive() -> None:
    """The column enters the loss: a 'negative' that is the positive key's own input costs log(1 + p) more,
    p the positive's softmax probability (about 0.06 for this untrained encoder)."""
    batch = toy_sampler(np.random.default_rng(6), 16)
    twin = PairBatch(**{**batch.__dict__})
    twin.negative_images, twin.negative_boxes_i, twin.negative_boxes_j = (
        batch.key_images,
        batch.key_boxes_i,
        batch.key_boxes_j,
    )
    losses = []
    for b in (batch, twin):
        still = config(augment=dict.fromkeys(MILD_AUGMENT, 0.0))
        trainer = MocoTrainer(still, lambda rng, n, b=b: b, log=lambda s: None)
        losses.append(trainer.train_step())
    assert losses[1] > losses[0] + 0.02


def test_hard_negative_options_are_checked() -> None:
    with pytest.raises(ValueError, match="hard_negatives_per_batch"):
        TrainConfig(hard_negatives_per_batch=4)
    with pytest.raises(ValueError, match="hard_negatives_per_batch"):
        TrainConfig(hard_negatives="x.npz", hard_negatives_per_batch=4, kind="object")
    with pytest.raises(ValueError, match="hard_negatives_per_batch"):
        TrainConfig(hard_negatives="x.npz", hard_negatives_per_batch=65, batch_size=64)
