"""Training the shared-trunk encoder on frame-grouped batches (issue 22, part 2): the sampler's frame pairs,
the loss falling on a toy task, training's pair embeddings equal to inference's, export, reload, resume."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from csr_ros.datasets.training_set import TrainingSet
from csr_ros.model.checkpoint import load_checkpoint
from csr_ros.model.encoder import EncoderConfig, get_config, register_config
from csr_ros.model.inference import FrameEncoder
from csr_ros.model.shared_trunk import ARCHITECTURE, COLOUR_ARCHITECTURE, SharedTrunkEncoder, frame_inputs
from csr_ros.training.moco import EDGE, NODE, FrameBatch, MocoTrainer, TrainConfig
from csr_ros.training.train_encoder import load_train_config, main, make_sampler
from test.training.test_moco import config as moco_config

REPO = Path(__file__).resolve().parents[2]


# The toy task at 64 px: shared_tiny's 32 px leave a 2 x 2 trunk map, too coarse to tell boxes apart. One
# toy config per shared-trunk architecture, at the same sizes.
TOY, TOY_COLOUR = (
    register_config(
        EncoderConfig(
            name,
            image_size=64,
            width=8,
            feature_dim=32,
            head_hidden=16,
            embedding_dim=24,
            architecture=architecture,
        ),
        overwrite=True,
    )
    for name, architecture in (("shared_toy64", ARCHITECTURE), ("shared_toy64_colour", COLOUR_ARCHITECTURE))
)


def toy_frames(rng: np.random.Generator, frames: int = 6) -> FrameBatch:
    """Frames of 4 x 4 random colour blocks with 3 boxes each on distinct blocks, every ordered pair a sample;
    the key is the same frame shifted by 2 px (boxes with it). The other pairs of a frame, the in-batch
    negatives, differ from the positive only in which blocks their boxes cover."""
    grid = rng.integers(0, 256, size=(frames, 4, 4, 3), dtype=np.uint8)
    images = np.repeat(np.repeat(grid, 16, axis=1), 16, axis=2)
    cells = np.stack([rng.choice(16, 3, replace=False) for _ in range(frames)])
    x0, y0 = (cells % 4) * 16.0, (cells // 4) * 16.0
    boxes = np.stack([x0, y0, x0 + 16, y0 + 16], axis=2).astype(np.float32)
    f, i, j = (a.ravel() for a in np.meshgrid(np.arange(frames), np.arange(3), np.arange(3), indexing="ij"))
    shift = np.array([2, 0, 2, 0], np.float32)
    return FrameBatch(
        images,
        np.roll(images, 2, axis=2),
        f,
        f,
        boxes[f, i],
        boxes[f, j],
        boxes[f, i] + shift,
        boxes[f, j] + shift,
        np.where(i == j, NODE, EDGE),
        (f * 3 + i) * 3 + j,
    )


def config(**overrides) -> TrainConfig:
    """test_moco's toy run, on the shared-trunk toy config with in-batch negatives."""
    return moco_config(**{"encoder": TOY.name, "lr": 0.03, "in_batch_negatives": True, **overrides})


def test_frame_groups_are_two_views_of_the_objects_they_share(files: tuple[Path, Path]) -> None:
    data = TrainingSet.load(files[0])
    fp = data.sample_frame_groups(np.random.default_rng(0), 5, 6)
    assert len(fp.query_frames) == len(fp.key_frames) == 5 and 0 < len(fp) <= 5 * 6
    q, k = fp.query_frames[fp.slot], fp.key_frames[fp.slot]
    # One room and configuration, two poses: the same trajectory's objects from another point of view.
    assert (q != k).all() and (data.frame_room[q] == data.frame_room[k]).all()
    assert (data.frame_configuration[q] == data.frame_configuration[k]).all()
    assert (data.box_frame[fp.query_box_i] == q).all() and (data.box_frame[fp.key_box_j] == k).all()
    inst = data.box_instance
    assert (inst[fp.query_box_i] == inst[fp.key_box_i]).all() and (
        inst[fp.query_box_j] == inst[fp.key_box_j]
    ).all()
    assert np.array_equal(fp.is_node, inst[fp.query_box_i] == inst[fp.query_box_j])
    # Every object the two views share is a node positive before any edge is taken.
    for s in range(5):
        rows = fp.slot == s
        shared = np.intersect1d(
            data.boxes_of(int(fp.query_frames[s]))[1], data.boxes_of(int(fp.key_frames[s]))[1]
        )
        nodes = fp.is_node[rows]
        assert nodes.sum() == min(shared.size, 6) and not (np.diff(nodes.astype(int)) > 0).any()
    # Equal samples share a group; different pairs never do.
    keys = {(int(data.frame_room[a]), int(data.frame_configuration[a]), int(inst[b]), int(inst[c])): int(g)
            for a, b, c, g in zip(q, fp.query_box_i, fp.query_box_j, fp.group, strict=True)}  # fmt: skip
    assert len(set(keys.values())) == len(keys)
    objects = data.sample_frame_groups(np.random.default_rng(1), 4, 6, across_configurations=True)
    qo, ko = objects.query_frames[objects.slot], objects.key_frames[objects.slot]
    assert objects.is_node.all() and (data.frame_configuration[qo] != data.frame_configuration[ko]).all()
    with pytest.raises(ValueError, match=">= 1"):
        data.sample_frame_groups(np.random.default_rng(0), 0, 6)


def test_frame_groups_per_scene_draw_consecutive_frame_pairs_from_one_room(files: tuple[Path, Path]) -> None:
    data = TrainingSet.load(files[0])
    fp = data.sample_frame_groups(np.random.default_rng(3), 6, 6, per_scene=3)
    scene = [(int(data.frame_room[f]), int(data.frame_configuration[f])) for f in fp.query_frames]
    assert scene[0] == scene[1] == scene[2] and scene[3] == scene[4] == scene[5]
    assert len({(int(a), int(b)) for a, b in zip(fp.query_frames, fp.key_frames, strict=True)}) > 1
    # The same object seen in two frame pairs of the scene has one group (masked, never a negative).
    first = fp.slot < 3
    pair = data.box_instance[fp.query_box_i[first]] * 4096 + data.box_instance[fp.query_box_j[first]]
    groups = fp.group[first]
    assert all(len(set(groups[pair == v].tolist())) == 1 for v in pair)
    assert len(set(groups.tolist())) == len(set(pair.tolist())) < len(pair)  # repeats across frame pairs
    drawn = sum(len(data.sample_frame_groups(np.random.default_rng(s), 6, 6, per_scene=3)) for s in range(5))
    rooms = {int(data.frame_room[f]) for s in range(20)
             for f in data.sample_frame_groups(np.random.default_rng(s), 2, 6).query_frames}  # fmt: skip
    assert drawn > 0 and len(rooms) > 1  # per_scene 1 still mixes rooms
    for bad in ({"per_scene": 0}, {"per_scene": 2, "across_configurations": True}):
        with pytest.raises(ValueError, match="per_scene"):
            data.sample_frame_groups(np.random.default_rng(0), 4, 6, **bad)
    with pytest.raises(ValueError, match="frame_pairs_per_scene"):
        TrainConfig(encoder=TOY.name, kind="object", frame_pairs_per_scene=2)
    with pytest.raises(ValueError, match="pairs_per_frame > 0"):  # no sampler would use it
        TrainConfig(encoder=TOY.name, kind="scene", frame_pairs_per_scene=2)


def test_shared_trunk_training_lowers_the_loss_on_a_toy_task() -> None:
    trainer = MocoTrainer(config(steps=120), lambda rng, batch: toy_frames(rng), log=lambda s: None)
    assert trainer.shared and isinstance(trainer.query, SharedTrunkEncoder)
    held_out = toy_frames(np.random.default_rng(123), 8).to_pairs()
    before, _ = trainer.evaluate(held_out)
    trainer.train()
    after, accuracy = trainer.evaluate(held_out)
    losses = trainer.losses
    assert len(losses) == 120 and all(np.isfinite(losses)) and trainer.last_batch_pairs == 54
    assert np.mean(losses[-10:]) < np.mean(losses[:10]) - 1.0
    # Held out, each pair against all 72 of 8 new frames (per-pair inputs, the CSREncoder-style entry point).
    assert after < before - 0.5 and accuracy > 0.7


@pytest.mark.parametrize("encoder", [TOY.name, TOY_COLOUR.name])
def test_training_embeds_pairs_as_the_frame_encoder_does(tmp_path: Path, encoder: str) -> None:
    """The trainer's one-pass-per-frame pair embeddings (eval mode, no augmentation) equal what inference
    (FrameEncoder, from the exported checkpoint) gives the same frame and boxes, for both shared-trunk
    architectures."""
    trainer = MocoTrainer(
        config(steps=3, encoder=encoder), lambda rng, batch: toy_frames(rng), log=lambda s: None
    )
    trainer.train()
    trainer.query.eval()
    batch = toy_frames(np.random.default_rng(5), 2)
    hw = batch.query_images.shape[1:3]
    with torch.no_grad():
        pre = trainer._shared_pre(
            trainer.query,
            trainer._frame_rgb(batch.query_images, augment=False),
            batch.query_frame,
            trainer._unit_boxes(batch.query_boxes_i, hw),
            trainer._unit_boxes(batch.query_boxes_j, hw),
        )
        z = trainer.query.embed(pre)[1].numpy()
    from csr_ros.model.checkpoint import save_checkpoint

    path = save_checkpoint(tmp_path / "e.pt", trainer.query.float().eval(), trainer.encoder_config, {})
    encoder = FrameEncoder(path, path, bf16=False)
    image, boxes = batch.query_images[0], batch.query_boxes_i[batch.query_frame == 0][::3]
    out = encoder.encode_frame(image, boxes)
    rows = np.nonzero(batch.query_frame == 0)[0]
    node_rows = rows[batch.kind[rows] == NODE]
    np.testing.assert_allclose(out.node_features, z[node_rows], atol=1e-4)
    # Edges in the LocalGraph's row-major order, as the toy batch lists them.
    np.testing.assert_allclose(out.edge_features, z[rows[batch.kind[rows] == EDGE]], atol=1e-4)
    # And the frame inputs the trainer quantises are inference's.
    _, unit = frame_inputs(image, boxes, trainer.encoder_config.image_size)
    assert torch.equal(unit, trainer._unit_boxes(boxes, hw))


def test_frame_grouped_resume_is_exact(tmp_path: Path) -> None:
    def sampler(rng: np.random.Generator, batch: int) -> FrameBatch:
        return toy_frames(rng, 4)

    straight = MocoTrainer(config(steps=6, warmup_steps=2), sampler, log=lambda s: None)
    straight.train()
    interrupted = MocoTrainer(config(steps=6, warmup_steps=2), sampler, log=lambda s: None)
    interrupted.train(tmp_path / "state.pt", stop_after=3)
    resumed = MocoTrainer.resume(tmp_path / "state.pt", sampler, log=lambda s: None)
    assert resumed.step == 3 and resumed.shared
    resumed.train()
    assert resumed.losses == straight.losses
    for a, b in zip(resumed.query.state_dict().values(), straight.query.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert torch.equal(resumed.queues, straight.queues)


def test_a_per_pair_encoder_trains_on_frame_batches_and_a_shared_trunk_on_pair_batches() -> None:
    per_pair = MocoTrainer(
        config(encoder="tiny", steps=2), lambda rng, b: toy_frames(rng, 3), log=lambda s: None
    )
    per_pair.train()
    assert not per_pair.shared and per_pair.last_batch_pairs == 27 and all(np.isfinite(per_pair.losses))
    shared = MocoTrainer(config(steps=2), lambda rng, b: toy_frames(rng, 3).to_pairs(), log=lambda s: None)
    shared.train()
    assert shared.shared and shared.last_batch_pairs == 27 and all(np.isfinite(shared.losses))
    with pytest.raises(ValueError, match="whole frames"):
        MocoTrainer(config(crop_min_scale=0.5), lambda rng, b: toy_frames(rng), log=lambda s: None)
    with pytest.raises(ValueError, match="pairs_per_frame needs frame_pairs_per_batch"):
        config(pairs_per_frame=4)


def _write_config(tmp_path: Path, triplets: Path, **extra) -> Path:
    values = dict(
        encoder="shared_tiny",
        kind="scene",
        steps=3,
        batch_size=8,
        queue_size=64,
        warmup_steps=1,
        bf16=False,
        log_every=1,
        checkpoint_every=1,
        frame_pairs_per_batch=3,
        pairs_per_frame=6,
        in_batch_negatives=True,
        hard_negatives=str(triplets),
        hard_negatives_per_batch=2,
    )
    values.update(extra)
    path = tmp_path / "shared.yaml"
    path.write_text(yaml.safe_dump(values), encoding="utf-8")
    return path


def test_train_encoder_trains_exports_and_resumes_a_shared_trunk(
    tmp_path: Path, files: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    train, triplets = files
    data = TrainingSet.load(train)
    batch = make_sampler(data, "scene", 0, 3, 6)(np.random.default_rng(0), 8)
    assert isinstance(batch, FrameBatch) and len(batch.query_images) == 3
    out = tmp_path / "run"
    cfg = _write_config(tmp_path, triplets)
    assert main(["--config", str(cfg), "--data", str(train), "--out", str(out)]) == 0
    log = capsys.readouterr().out
    assert "2 hard-negative triplets per batch" in log and "step 3/3" in log and "'shared_tiny'" in log
    state = torch.load(out / "state.pt", weights_only=True)
    assert state["step"] == 3 and len(state["losses"]) == 3
    model, encoder_config, extra = load_checkpoint(out / "encoder.pt")  # weights_only inside
    assert isinstance(model, SharedTrunkEncoder) and encoder_config.name == "shared_tiny"
    assert extra["train_config"]["pairs_per_frame"] == 6 and extra["steps"] == 3
    encoder = FrameEncoder(out / "encoder.pt", out / "encoder.pt", bf16=False)
    image = data.decode(np.array([0]))[0]
    boxes, _ = data.boxes_of(0)
    feats = encoder.encode_frame(image, boxes)
    n = len(boxes)
    assert feats.node_features.shape == (n, 24) and feats.edge_features.shape == (n * (n - 1), 24)
    assert np.isfinite(feats.node_features).all()
    # Rerunning with more steps resumes from the state, keeping the first steps' losses.
    assert main(["--config", str(cfg), "--data", str(train), "--out", str(out), "--steps", "5"]) == 0
    assert "resuming" in capsys.readouterr().out
    resumed = torch.load(out / "state.pt", weights_only=True)
    assert resumed["step"] == 5 and resumed["losses"][:3] == state["losses"]
    # Once more at the same steps: nothing left to train, and the encoder and its record stay as they were.
    written = (out / "encoder.pt").read_bytes()
    assert main(["--config", str(cfg), "--data", str(train), "--out", str(out), "--steps", "5"]) == 0
    assert "at its last step" in capsys.readouterr().out
    assert (out / "encoder.pt").read_bytes() == written
    # Without the encoder (a run killed between its last state and the export), it is written again.
    (out / "encoder.pt").unlink()
    assert main(["--config", str(cfg), "--data", str(train), "--out", str(out), "--steps", "5"]) == 0
    assert load_checkpoint(out / "encoder.pt")[2]["steps"] == 5


def test_the_shared_trunk_training_configs_parse() -> None:
    found = sorted((REPO / "config" / "training" / "shared").glob("*.yaml"))
    assert {"object", "scene"} <= {p.stem for p in found}
    for path in found:
        c = load_train_config(path, {})
        shared = get_config(c.encoder).architecture in (ARCHITECTURE, COLOUR_ARCHITECTURE)
        assert shared and c.pairs_per_frame > 0 and c.frame_pairs_per_batch > 0, path.name
        assert c.in_batch_negatives, path.name
    assert load_train_config(found[0].parent / "scene.yaml", {}).hard_negatives_per_batch > 0
