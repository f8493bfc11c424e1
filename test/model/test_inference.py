"""FrameEncoder.encode_frame: n^2 ordered pairs, edge ordering, clipping, errors, batching, determinism."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from csr_ros.core.local_graph import LocalGraph, edge_index, edge_pairs
from csr_ros.eval import bench_encoder
from csr_ros.model.checkpoint import save_checkpoint
from csr_ros.model.encoder import CSREncoder, EncoderConfig, get_config, make_input
from csr_ros.model.inference import FrameEncoder, FrameFeatures, clip_boxes, to_local_graph

TINY = get_config("tiny")
# Object encoder with a different input size and embedding dim, so the two paths cannot be confused.
TINY_OBJ = EncoderConfig("tiny-obj", image_size=40, width=8, feature_dim=16, head_hidden=8, embedding_dim=12)
L, LO = TINY.embedding_dim, TINY_OBJ.embedding_dim


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def models() -> tuple[CSREncoder, CSREncoder]:
    torch.manual_seed(0)
    scene, objects = CSREncoder(TINY).eval(), CSREncoder(TINY_OBJ).eval()
    # Non-trivial BN statistics, as a trained model has.
    with torch.no_grad():
        for m, cfg in ((scene, TINY), (objects, TINY_OBJ)):
            m.train()
            m(torch.randn(16, 5, cfg.image_size, cfg.image_size))
            m.eval()
    return scene, objects


@pytest.fixture
def frame_encoder(models: tuple[CSREncoder, CSREncoder]) -> FrameEncoder:
    scene, objects = models
    return FrameEncoder(copy.deepcopy(scene), (copy.deepcopy(objects), TINY_OBJ), batch_size=100)


@pytest.fixture(scope="module")
def image() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (60, 80, 3), dtype=np.uint8)


BOXES3 = np.array([[2, 3, 30, 40], [40, 10, 75, 55], [10, 30, 50, 58]], np.float32)


def _direct(model: CSREncoder, image: np.ndarray, bi: np.ndarray, bj: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        x = make_input(image, bi[None], bj[None], model.config.image_size)
        return model(x)[0].numpy()


def test_zero_boxes(frame_encoder: FrameEncoder, image: np.ndarray) -> None:
    for boxes in (np.zeros((0, 4), np.float32), [], np.zeros(0)):
        f = frame_encoder.encode_frame(image, boxes)
        assert f.node_features.shape == (0, L) and f.edge_features.shape == (0, L)
        assert f.object_features.shape == (0, LO) and f.boxes.shape == (0, 4)
        assert f.node_features.dtype == f.object_features.dtype == np.float32
        assert f.num_boxes == 0
    graph = to_local_graph(f, step=4)
    assert graph.num_nodes == 0 and graph.feature_dim == L and graph.object_feature_dim == LO


def test_one_box(frame_encoder: FrameEncoder, image: np.ndarray, models: tuple) -> None:
    f = frame_encoder.encode_frame(image, BOXES3[:1])
    assert f.node_features.shape == (1, L) and f.edge_features.shape == (0, L)
    assert f.object_features.shape == (1, LO)
    np.testing.assert_allclose(f.node_features[0], _direct(models[0], image, BOXES3[0], BOXES3[0]), atol=1e-5)


def test_three_boxes_all_pairs_in_local_graph_order(
    frame_encoder: FrameEncoder, image: np.ndarray, models: tuple[CSREncoder, CSREncoder]
) -> None:
    scene, objects = models
    f = frame_encoder.encode_frame(image, BOXES3)
    assert f.node_features.shape == (3, L) and f.edge_features.shape == (6, L)
    assert f.object_features.shape == (3, LO)
    for arr in (f.node_features, f.edge_features, f.object_features):
        assert arr.dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(arr, axis=1), 1.0, atol=1e-6)
    for i, j in edge_pairs(3):
        row = edge_index(int(i), int(j), 3)
        np.testing.assert_allclose(
            f.edge_features[row], _direct(scene, image, BOXES3[i], BOXES3[j]), atol=1e-5
        )
    for i in range(3):
        np.testing.assert_allclose(f.node_features[i], _direct(scene, image, BOXES3[i], BOXES3[i]), atol=1e-5)
        np.testing.assert_allclose(
            f.object_features[i], _direct(objects, image, BOXES3[i], BOXES3[i]), atol=1e-5
        )
    # (i, j) and (j, i) are different inputs, hence different edges.
    assert not np.allclose(f.edge_features[edge_index(0, 1, 3)], f.edge_features[edge_index(1, 0, 3)])


def test_to_local_graph(frame_encoder: FrameEncoder, image: np.ndarray) -> None:
    f = frame_encoder.encode_frame(image, BOXES3)
    graph = to_local_graph(f, step=7, instance_ids=[5, -1, 9])
    assert isinstance(graph, LocalGraph)
    assert graph.step == 7 and graph.num_nodes == 3 and graph.num_edges == 6
    np.testing.assert_allclose(graph.edge_feature(2, 1), f.edge_features[edge_index(2, 1, 3)], atol=1e-6)
    np.testing.assert_allclose(graph.object_features, f.object_features, atol=1e-6)
    assert graph.instance_ids.tolist() == [5, -1, 9]
    np.testing.assert_array_equal(graph.boxes, f.boxes)


def test_boxes_partly_outside_are_clipped(frame_encoder: FrameEncoder, image: np.ndarray) -> None:
    outside = BOXES3.copy()
    outside[0] = [-20, -5, 30, 40]
    outside[1] = [40, 10, 200, 99]
    f = frame_encoder.encode_frame(image, outside)
    expect = BOXES3.copy()
    expect[0] = [0, 0, 30, 40]
    expect[1] = [40, 10, 80, 60]
    np.testing.assert_array_equal(f.boxes, expect)
    g = frame_encoder.encode_frame(image, expect)
    assert np.array_equal(f.edge_features, g.edge_features) and np.array_equal(
        f.node_features, g.node_features
    )


@pytest.mark.parametrize(
    ("box", "match"),
    [
        ([10, 10, 10, 20], "box 1 .* degenerate"),
        ([10, 20, 30, 5], "box 1 .* degenerate"),
        ([90, 10, 120, 20], "box 1 .* degenerate"),  # entirely right of the 80 px wide image
        ([-30, -30, -1, -1], "box 1 .* degenerate"),
        ([np.nan, 0, 5, 5], "box 1 .* NaN or Inf"),
        ([0, 0, np.inf, 5], "box 1 .* NaN or Inf"),
    ],
)
def test_degenerate_boxes_rejected(
    frame_encoder: FrameEncoder, image: np.ndarray, box: list, match: str
) -> None:
    boxes = np.array([BOXES3[0].tolist(), box], np.float64)
    with pytest.raises(ValueError, match=match):
        frame_encoder.encode_frame(image, boxes)


@pytest.mark.parametrize(
    "boxes", [np.zeros((2, 3)), np.array([1, 2, 3, 4]), np.zeros((1, 2, 4)), [[1, 2]], np.zeros((1, 0))]
)
def test_wrong_box_shapes_rejected(frame_encoder: FrameEncoder, image: np.ndarray, boxes: object) -> None:
    with pytest.raises(ValueError, match=r"shape \(n, 4\)"):
        frame_encoder.encode_frame(image, boxes)


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((60, 80, 3), np.float32),
        np.zeros((60, 80), np.uint8),
        np.zeros((60, 80, 4), np.uint8),
        np.zeros((0, 80, 3), np.uint8),
        [[[0, 0, 0]]],
    ],
)
def test_bad_images_rejected(frame_encoder: FrameEncoder, bad: object) -> None:
    with pytest.raises(ValueError, match="image"):
        frame_encoder.encode_frame(bad, BOXES3)  # type: ignore[arg-type]


def test_clip_boxes_helper() -> None:
    out = clip_boxes([[-1.5, 2, 10, 99]], (50, 8))
    assert out.dtype == np.float32 and out.tolist() == [[0.0, 2.0, 8.0, 50.0]]


def test_batching_does_not_change_results(models: tuple, image: np.ndarray) -> None:
    scene, objects = models
    big = FrameEncoder(copy.deepcopy(scene), copy.deepcopy(objects), batch_size=100)
    small = FrameEncoder(copy.deepcopy(scene), copy.deepcopy(objects), batch_size=2)
    a, b = big.encode_frame(image, BOXES3), small.encode_frame(image, BOXES3)
    for x, y in zip(
        (a.node_features, a.edge_features, a.object_features),
        (b.node_features, b.edge_features, b.object_features),
        strict=True,
    ):
        np.testing.assert_allclose(x, y, atol=1e-5)


def test_deterministic(frame_encoder: FrameEncoder, image: np.ndarray, models: tuple, tmp_path: Path) -> None:
    a = frame_encoder.encode_frame(image, BOXES3)
    b = frame_encoder.encode_frame(image.copy(), BOXES3.copy())
    for name in ("node_features", "edge_features", "object_features", "boxes"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    # Through checkpoint files too: a fresh FrameEncoder from disk gives bitwise the same output.
    scene, objects = models
    sp = save_checkpoint(tmp_path / "scene.pt", scene, TINY, {"kind": "scene"})
    op = save_checkpoint(tmp_path / "object.pt", objects, TINY_OBJ, {"kind": "object"})
    c = FrameEncoder(sp, str(op)).encode_frame(image, BOXES3)
    for name in ("node_features", "edge_features", "object_features"):
        assert np.array_equal(getattr(a, name), getattr(c, name)), name


def test_bf16_runs_and_is_close_to_fp32(models: tuple, image: np.ndarray) -> None:
    scene, objects = models
    fp32 = FrameEncoder(copy.deepcopy(scene), copy.deepcopy(objects)).encode_frame(image, BOXES3)
    enc = FrameEncoder(copy.deepcopy(scene), copy.deepcopy(objects), bf16=True)
    assert enc.channels_last
    bf = enc.encode_frame(image, BOXES3)
    assert isinstance(bf, FrameFeatures)
    for x, y in ((fp32.node_features, bf.node_features), (fp32.edge_features, bf.edge_features)):
        assert y.dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(y, axis=1), 1.0, atol=1e-5)
        assert float(np.min(np.sum(x * y, axis=1))) > 0.95
    assert float(np.min(np.sum(fp32.object_features * bf.object_features, axis=1))) > 0.95


def test_constructor_errors(models: tuple) -> None:
    scene, objects = models
    with pytest.raises(ValueError, match="batch_size"):
        FrameEncoder(scene, objects, batch_size=0)
    with pytest.raises(ValueError, match="built with config"):
        FrameEncoder((scene, TINY_OBJ), objects)
    with pytest.raises(TypeError):
        FrameEncoder(object(), objects)  # type: ignore[arg-type]
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        FrameEncoder("missing.pt", objects)


def test_bench_encoder_quick(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "bench.json"
    assert bench_encoder.main(["--quick", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "machine:" in text and "threads=" in text
    assert "pairs/s" in text and "ratio" in text and "bf16" in text and "fp32" in text
    data = json.loads(out.read_text())
    assert len(data["rows"]) == 4  # tiny fp32 (the reference) and tiny bf16, at n = 2, 3
    assert {r["precision"] for r in data["rows"]} == {"fp32", "bf16"}
    ref = [r for r in data["rows"] if r["precision"] == "fp32"]
    assert all(r["ratio_to_reference"] == 1.0 for r in ref)
    assert {r["boxes"]: r["inputs"] for r in ref} == {2: 6, 3: 12}


def test_bench_encoder_times_the_shipped_configs_and_more(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The default is the shipped checkpoints' own configs (scene and object may differ); --also adds more."""
    out = tmp_path / "bench.json"
    args = ["--reference", "tiny", "--also", "tiny", "--sizes", "1", "--repeats", "1", "--json", str(out)]
    assert bench_encoder.main(args) == 0
    scene, object_ = bench_encoder.shipped_configs()
    data = json.loads(out.read_text())
    labels = [r["config"] for r in data["rows"]]
    assert labels[0] == "tiny" and sum(label.startswith("shipped (") for label in labels) == 2
    assert labels.count("tiny") == 2  # the reference in fp32; --also adds only its bf16, not fp32 again
    shipped = next(v for k, v in data["configs"].items() if k.startswith("shipped"))
    assert shipped == {"scene": scene.to_dict(), "object": object_.to_dict()}
    row = next(r for r in data["rows"] if r["config"].startswith("shipped"))
    assert (row["image_size"], row["object_image_size"]) == (scene.image_size, object_.image_size)
    assert row["pair_window"] == scene.pair_window
    text = capsys.readouterr().out
    assert "shipped (" in text and "object px" in text and "window" in text
    with pytest.raises(SystemExit):
        bench_encoder.main(["--also", "no_such_config", "--sizes", "1", "--repeats", "1"])
    # "scene+object": two registered configs together (the per-pair encoders shipped before: fast192+fast)
    args = ["--reference", "tiny", "--configs", "tiny+shared_tiny", "--precision", "fp32", "--sizes", "1",
            "--repeats", "1", "--json", str(out)]  # fmt: skip
    assert bench_encoder.main(args) == 0
    data = json.loads(out.read_text())
    assert data["configs"]["tiny+shared_tiny"]["object"]["name"] == "shared_tiny"
    assert data["configs"]["tiny+shared_tiny"]["scene"]["name"] == "tiny"


def test_bench_encoder_says_when_the_shipped_checkpoints_are_missing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(bench_encoder, "shipped_checkpoint", lambda kind: tmp_path / f"{kind}.pt")
    with pytest.raises(SystemExit) as exc:
        bench_encoder.main(["--sizes", "1", "--repeats", "1"])
    assert exc.value.code == 2
    assert "needs the shipped checkpoints" in capsys.readouterr().err
    assert bench_encoder.main(["--quick"]) == 0  # a registered config needs no checkpoint
