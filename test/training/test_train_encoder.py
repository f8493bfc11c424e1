"""train_encoder: hard-negative triplets from training rooms join the scene encoder's batches."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from csr_ros.datasets.retrieval import RetrievalSet, build_retrieval_triplets
from csr_ros.datasets.retrieval import main as retrieval_main
from csr_ros.datasets.training_set import TrainingSet
from csr_ros.model.checkpoint import load_checkpoint
from csr_ros.model.encoder import get_config
from csr_ros.model.shared_trunk import COLOUR_ARCHITECTURE
from csr_ros.training.moco import EDGE, NODE
from csr_ros.training.train_encoder import load_train_config, main, make_sampler, with_hard_negatives
from test.training.conftest import POSES


def test_scene_group_ids_find_the_group_of_a_pair(files: tuple[Path, Path]) -> None:
    data = TrainingSet.load(files[0])
    g = np.arange(data.num_node_groups + data.num_edge_groups)
    first = np.array([data.scene_group(int(k))[0] for k in g])  # (frame, box row i, box row j)
    found = data.scene_group_ids(
        data.frame_room[first[:, 0]],
        data.frame_configuration[first[:, 0]],
        data.box_instance[first[:, 1]],
        data.box_instance[first[:, 2]],
    )
    np.testing.assert_array_equal(found, g)
    assert data.scene_group_ids([0], [0], [10**6], [10**6]).tolist() == [-1]


def test_hard_negative_batches_put_the_triplets_first(files: tuple[Path, Path]) -> None:
    data, trip = TrainingSet.load(files[0]), RetrievalSet.load(files[1])
    sampler = with_hard_negatives(make_sampler(data, "scene"), data, trip, 3)
    batch = sampler(np.random.default_rng(0), 10)
    assert len(batch.kind) == 10 and len(batch.negative_images) == 3
    assert batch.query_images.shape == batch.key_images.shape and batch.negative_images.shape[0] == 3
    # Each head row is one triplet: its query, positive and negative images and boxes belong together.
    for r in range(3):
        rows = np.stack([batch.query_boxes_i[r], batch.query_boxes_j[r], batch.key_boxes_i[r]])
        known = np.concatenate([trip.query_boxes, trip.positive_boxes[:, :1]], axis=1)
        same = (known == rows).all(axis=(1, 2))
        t = int(np.nonzero(same)[0][0])
        np.testing.assert_array_equal(batch.key_boxes_j[r], trip.positive_boxes[t, 1])
        np.testing.assert_array_equal(batch.negative_boxes_i[r], trip.negative_boxes[t, 0])
        np.testing.assert_array_equal(batch.negative_boxes_j[r], trip.negative_boxes[t, 1])
        np.testing.assert_array_equal(batch.query_images[r], trip.decode(trip.query_frame[t]))
        np.testing.assert_array_equal(batch.negative_images[r], trip.decode(trip.negative_frame[t]))
        assert batch.kind[r] == (NODE if trip.is_node[t] else EDGE)
        own = data.scene_group_ids([trip.room[t]], [0], [trip.instance_i[t]], [trip.instance_j[t]])[0]
        assert batch.group[r] == own if own >= 0 else batch.group[r] < 0  # never a base sample's group
    only = with_hard_negatives(make_sampler(data, "scene"), data, trip, 4)(np.random.default_rng(1), 4)
    assert len(only.kind) == 4 and len(only.negative_images) == 4


@pytest.fixture(scope="module")
def turned(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The fixture's triplets built again with the query's pose rendered after the move too."""
    root = tmp_path_factory.mktemp("turned")
    plain, moved = root / "plain.npz", root / "moved.npz"
    for path, flag in ((plain, False), (moved, True)):
        build_retrieval_triplets(
            [0], path, per_room=8, poses=POSES, splits={"train"}, progress=None, moved_query=flag
        )
    return plain, moved


def test_moved_query_renders_the_query_pose_after_the_move_and_keeps_the_triplets(turned) -> None:
    plain, moved = RetrievalSet.load(turned[0]), RetrievalSet.load(turned[1])
    assert plain.moved_query_frame is None and len(moved) == len(plain) > 0
    for role in ("query", "positive", "negative"):  # the same triplets, only more frames stored
        np.testing.assert_array_equal(getattr(moved, f"{role}_boxes"), getattr(plain, f"{role}_boxes"))
        np.testing.assert_array_equal(
            moved.decode(getattr(moved, f"{role}_frame")), plain.decode(getattr(plain, f"{role}_frame"))
        )
    for name in ("room", "instance_i", "instance_j", "moved_instance", "moved_distance"):
        np.testing.assert_array_equal(getattr(moved, name), getattr(plain, name))
    shown = moved.moved_query_frame >= 0
    assert shown.any() and moved.meta["num_moved_queries"] == int(shown.sum())
    for t in np.nonzero(shown)[0]:
        f, q = moved.moved_query_frame[t], moved.query_frame[t]
        np.testing.assert_array_equal(moved.frame_pose[f], moved.frame_pose[q])  # the query's pose
        assert moved.frame_moved[f] and not moved.frame_moved[q]
        assert (moved.moved_query_boxes[t, :, 2:] > moved.moved_query_boxes[t, :, :2]).all()
        # Pose A after the move is another image than before it.
        assert not np.array_equal(moved.decode(f), moved.decode(q))


def test_pose_seed_draws_other_views_of_the_room(turned, tmp_path: Path) -> None:
    plain = RetrievalSet.load(turned[0])
    other = tmp_path / "other.npz"
    meta = build_retrieval_triplets(
        [0], other, per_room=4, poses=12, splits={"train"}, progress=None, pose_seed=1
    )
    views = RetrievalSet.load(other)
    assert meta["pose_seed"] == 1 and "pose_seed" not in plain.meta
    seen = {tuple(p) for p in plain.frame_pose[~plain.frame_moved]}
    assert not seen & {tuple(p) for p in views.frame_pose[~views.frame_moved]}


def test_a_moved_query_set_with_missing_or_misshaped_arrays_is_refused(turned) -> None:
    from csr_ros.datasets.npz import DatasetError

    with np.load(turned[1]) as z:
        arrays = {k: z[k] for k in z.files}
    for broken in ({"moved_query_boxes": None}, {"moved_query_frame": arrays["moved_query_frame"][:-1]}):
        bad = {k: v for k, v in {**arrays, **broken}.items() if v is not None}
        with pytest.raises(DatasetError, match="moved-query arrays do not match"):
            RetrievalSet({}, bad)
    bad = {**arrays, "moved_query_frame": np.full_like(arrays["moved_query_frame"], 10**6)}
    with pytest.raises(DatasetError, match="not stored"):
        RetrievalSet({}, bad)


def _drawn_triplets(batch, trip: RetrievalSet, count: int) -> list[int]:
    """The triplet index of each of a batch's first `count` (hard-negative) rows, found by its boxes."""
    known = np.concatenate([trip.query_boxes, trip.positive_boxes, trip.negative_boxes], axis=1)
    found = []
    for r in range(count):
        rows = np.stack([getattr(batch, f"{role}_boxes_{k}")[r] for role in ("query", "key", "negative")
                         for k in "ij"])  # fmt: skip
        found.append(int(np.nonzero((known == rows).all(axis=(1, 2)))[0][0]))
    return found


def test_small_shift_weight_draws_the_small_shift_triplets_that_much_more_often(files) -> None:
    from csr_ros.training.moco import TrainConfig

    data, trip = TrainingSet.load(files[0]), RetrievalSet.load(files[1])
    shift = trip.moved_box_shift
    px = float(np.median(shift))
    small = shift < px
    assert 0 < small.sum() < len(trip)
    share = {}
    for weight in (1, 4):
        sampler = with_hard_negatives(
            make_sampler(data, "scene"), data, trip, 8, small_shift_weight=weight, small_shift_px=px
        )
        rng = np.random.default_rng(5)
        drawn = [t for _ in range(40) for t in _drawn_triplets(sampler(rng, 8), trip, 8)]
        share[weight] = float(small[drawn].mean())
    expected = {w: w * small.sum() / (w * small.sum() + (~small).sum()) for w in (1, 4)}
    for w in (1, 4):  # 320 draws: a standard error under 0.03
        assert abs(share[w] - expected[w]) < 0.1, (share, expected)
    # Weight 1 is the uniform draw of before: one generator call over the triplets, nothing remapped (a
    # batch of only hard negatives draws no base samples first).
    plain = with_hard_negatives(make_sampler(data, "scene"), data, trip, 8, small_shift_weight=1)
    uniform = np.random.default_rng(9).integers(len(trip), size=8).tolist()
    assert _drawn_triplets(plain(np.random.default_rng(9), 8), trip, 8) == uniform
    with pytest.raises(ValueError, match="small_shift_weight must be"):
        TrainConfig(small_shift_weight=0)
    with pytest.raises(ValueError, match="small_shift_weight must be"):
        TrainConfig(small_shift_weight=2.5)
    with pytest.raises(ValueError, match="needs hard negatives"):
        TrainConfig(small_shift_weight=3)
    with pytest.raises(ValueError, match="small_shift_px must be"):
        TrainConfig(small_shift_px=0.0)


def _config(tmp_path: Path, triplets: Path, **extra: object) -> Path:
    values = dict(
        encoder="tiny",
        kind="scene",
        steps=3,
        batch_size=8,
        queue_size=32,
        warmup_steps=1,
        bf16=False,
        log_every=1,
        checkpoint_every=10,
        hard_negatives=str(triplets),
        hard_negatives_per_batch=4,
    )
    values.update(extra)
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(values), encoding="utf-8")
    return path


def test_train_encoder_with_hard_negatives(
    tmp_path: Path, files: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    train, triplets = files
    out = tmp_path / "run"
    assert main(["--config", str(_config(tmp_path, triplets)), "--data", str(train), "--out", str(out)]) == 0
    log = capsys.readouterr().out
    assert "4 hard-negative triplets per batch" in log and "step 3/3" in log
    model, _, extra = load_checkpoint(out / "encoder.pt")
    assert extra["train_config"]["hard_negatives_per_batch"] == 4 and extra["steps"] == 3
    # Random crops reach queries, keys and hard negatives alike, and the log and checkpoint say so.
    cropped = tmp_path / "cropped"
    cfg = _config(tmp_path, triplets, crop_min_scale=0.6)
    assert main(["--config", str(cfg), "--data", str(train), "--out", str(cropped)]) == 0
    assert "random crops of side 60%-100 % of each frame" in capsys.readouterr().out
    assert load_checkpoint(cropped / "encoder.pt")[2]["train_config"]["crop_min_scale"] == 0.6


def test_train_encoder_refuses_bad_hard_negatives(
    tmp_path: Path, files: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    train, triplets = files
    missing = _config(tmp_path, tmp_path / "none.npz")
    assert main(["--config", str(missing), "--data", str(train), "--out", str(tmp_path / "a")]) == 1
    assert "does not exist" in capsys.readouterr().err
    held_out = tmp_path / "val.npz"  # val triplets must never train
    build_retrieval_triplets([100_000], held_out, per_room=2, poses=12, progress=None)
    cfg = _config(tmp_path, held_out)
    assert main(["--config", str(cfg), "--data", str(train), "--out", str(tmp_path / "b")]) == 1
    err = capsys.readouterr().err
    assert "train split only, not seed 100000 (val)" in err and "--split train" in err


def test_retrieval_cli_builds_train_triplets_only_on_request(tmp_path: Path) -> None:
    out = tmp_path / "t.npz"
    args = ["--rooms", "1", "--per-room", "2", "--poses", "6", "--out", str(out)]
    assert retrieval_main(["--split", "train", *args]) == 0
    assert RetrievalSet.load(out).room.tolist()[0] == 0
    with pytest.raises(ValueError, match="test/val split only"):
        build_retrieval_triplets([0], out, per_room=2, poses=6, progress=None)


REPO = Path(__file__).resolve().parents[2]


def _recipe(target: str) -> str:
    return (REPO / "Makefile").read_text(encoding="utf-8").split(f"\n{target}:", 1)[1].split("\n\n", 1)[0]


def test_make_weights_builds_what_each_shipped_training_config_needs() -> None:
    """make weights trains the shipped encoders in order: each train_encoder run reads data and hard negatives
    built before it and starts from a run before it; the exports are the last scene run and the object run."""
    recipe = _recipe("weights").replace("\\\n", " ").replace("$(SHARED)", "config/training/shared")
    built: list[str] = []
    runs: list[str] = []
    for line in recipe.splitlines():
        words = line.split()
        if "train_encoder" in line:
            config = load_train_config(REPO / words[words.index("--config") + 1], {})
            assert words[words.index("--data") + 1] in built, line
            if config.hard_negatives:
                assert config.hard_negatives in built, f"{line}: reads {config.hard_negatives}, not built"
            if config.init_from:
                assert any(config.init_from == f"{r}/encoder.pt" for r in runs), (config.init_from, runs)
            assert get_config(config.encoder).architecture == COLOUR_ARCHITECTURE, line
            runs.append(words[words.index("--out") + 1])
        elif "--out" in words:
            built.append(words[words.index("--out") + 1])
    scene_runs = [r for r in runs if "object" not in r]
    object_runs = [r for r in runs if "object" in r]
    assert len(scene_runs) == 3 and len(object_runs) == 1
    assert f"export_encoder {scene_runs[-1]}/encoder.pt --out $(WEIGHTS)/scene.pt --half" in recipe
    assert f"export_encoder {object_runs[0]}/encoder.pt --out $(WEIGHTS)/object.pt --half" in recipe
    obj = load_train_config(REPO / "config" / "training" / "shared" / "object_colour.yaml", {})
    assert obj.kind == "object" and obj.init_from == f"{scene_runs[-1]}/encoder.pt"


def test_make_weights_per_pair_builds_what_each_per_pair_config_needs() -> None:
    """Every per-pair scene stage starts from an earlier stage (in name order, the order make weights-per-pair
    trains them) and reads hard negatives that the recipe builds before the stages."""
    recipe = _recipe("weights-per-pair")
    built = [w.split()[0] for w in recipe.split("--out ")[1:]]
    stages = sorted((REPO / "config" / "training" / "scene").glob("*.yaml"))
    assert [p.stem[:3] for p in stages] == [f"{i:02d}_" for i in range(1, len(stages) + 1)]
    assert "for config in $(SCENE_STAGES)" in recipe and "--out $$stage" in recipe
    earlier: list[str] = []
    for path in stages:
        config = load_train_config(path, {})
        assert config.kind == "scene", path.name
        if config.init_from:
            assert any(config.init_from.startswith(f"runs/scene/{s}/") for s in earlier), (path.name, earlier)
        if config.hard_negatives:
            assert config.hard_negatives in built, f"{path.name} reads {config.hard_negatives}, not built"
        earlier.append(path.stem)
    obj = load_train_config(REPO / "config" / "training" / "object.yaml", {})
    assert obj.kind == "object" and "--config config/training/object.yaml" in recipe
    assert any(obj.init_from.startswith(f"runs/scene/{s}/") for s in earlier), obj.init_from


def test_experiment_configs_parse_and_say_they_are_not_shipped() -> None:
    """config/training/experiments/ holds the unshipped runs (docs/encoders.md): each still loads today."""
    found = sorted((REPO / "config" / "training" / "experiments").glob("*.yaml"))
    assert found
    for path in found:
        config = load_train_config(path, {})
        assert config.kind == "scene" and config.hard_negatives_per_batch > 0, path.name
        assert "not shipped" in path.read_text(encoding="utf-8"), path.name


def test_a_config_base_is_read_first_and_overridden(tmp_path: Path) -> None:
    (tmp_path / "stage1.yaml").write_text("kind: scene\nsteps: 7\nlr: 0.5\nseed: 1\n")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "stage2.yaml").write_text("base: ../stage1.yaml\nseed: 2\n")
    (tmp_path / "stage3.yaml").write_text("base: sub/stage2.yaml\nlr: 0.1\n")
    config = load_train_config(tmp_path / "stage3.yaml", {"steps": 9, "seed": None})
    assert (config.steps, config.lr, config.seed) == (9, 0.1, 2)
    (tmp_path / "a.yaml").write_text("base: b.yaml\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\n")
    with pytest.raises(ValueError, match="chain loops back"):
        load_train_config(tmp_path / "a.yaml", {})
    (tmp_path / "c.yaml").write_text("base: missing.yaml\n")
    with pytest.raises(FileNotFoundError, match="missing.yaml"):
        load_train_config(tmp_path / "c.yaml", {})
    (tmp_path / "d.yaml").write_text("base: [1]\n")
    with pytest.raises(ValueError, match="'base' must name another config file"):
        load_train_config(tmp_path / "d.yaml", {})
    (tmp_path / "e.yaml").write_text("base: sub\n")  # a folder
    with pytest.raises(ValueError, match="not a readable YAML config"):
        load_train_config(tmp_path / "e.yaml", {})
    (tmp_path / "f.yaml").write_text("steps: [1\n")
    with pytest.raises(ValueError, match="not a readable YAML config"):
        load_train_config(tmp_path / "f.yaml", {})
