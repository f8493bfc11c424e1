"""Depth and camera pose in bags: every depth form decodes back (16UC1 exactly, 32FC1, compressedDepth png),
bad payloads raise BagError, a bag without depth still reads, an independent mcap reader sees the topics."""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from csr_ros.bag import episode_bag
from csr_ros.bag.encoding import COMPRESSED_DEPTH_FORMAT, encode_compressed_depth
from csr_ros.bag.episode_bag import EpisodeBagWriter, write_episode_bags
from csr_ros.bag.reader import BagError, decode_depth, open_bag, read_episode
from csr_ros.bag.topics import CAMERA_POSE_TOPIC, COMPRESSED_DEPTH_TOPIC, DEPTH_TOPIC
from csr_ros.bag.typestore import csr_typestore
from csr_ros.core.geometry import pose_from_quaternion
from csr_ros.core.types import AgentPose
from csr_ros.sim.types import Observation

H, W = 30, 44
T = csr_typestore().types


def depth_mm_grid(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = np.rint(rng.uniform(0.4, 8.0, (H, W)) * 1000) / 1000
    d[rng.random((H, W)) < 0.1] = 0.0
    return d.astype(np.float32)


def header() -> object:
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=2), frame_id="camera"
    )


def image_msg(encoding: str, data: bytes, step: int, height: int = H, width: int = W, big: int = 0) -> object:
    return T["sensor_msgs/msg/Image"](
        header=header(), height=height, width=width, encoding=encoding, is_bigendian=big, step=step,
        data=np.frombuffer(data, np.uint8),
    )  # fmt: skip


def compressed_msg(fmt: str, data: bytes) -> object:
    return T["sensor_msgs/msg/CompressedImage"](
        header=header(), format=fmt, data=np.frombuffer(data, np.uint8)
    )


def test_16uc1_round_trip_is_exact() -> None:
    depth = depth_mm_grid(0)
    mm = np.rint(depth * 1000).astype("<u2")
    np.testing.assert_array_equal(decode_depth(image_msg("16UC1", mm.tobytes(), 2 * W)), depth)
    # Big-endian data and a padded row stride read the same.
    padded = np.zeros((H, W + 3), ">u2")
    padded[:, :W] = mm
    msg = image_msg("16UC1", padded.tobytes(), 2 * (W + 3), big=1)
    np.testing.assert_array_equal(decode_depth(msg), depth)


def test_32fc1_metres_with_nan_as_no_reading() -> None:
    depth = depth_mm_grid(1)
    f = depth.copy()
    f[depth == 0] = np.nan  # REP 118: NaN = no reading in 32FC1
    f[0, 0], f[0, 1] = np.inf, -1.0
    got = decode_depth(image_msg("32FC1", f.astype("<f4").tobytes(), 4 * W))
    expected = depth.copy()
    expected[0, 0] = expected[0, 1] = 0.0
    np.testing.assert_array_equal(got, expected)
    assert got.dtype == np.float32 and np.isfinite(got).all()


def test_compressed_depth_png_round_trip() -> None:
    depth = depth_mm_grid(2)
    payload = encode_compressed_depth(depth).tobytes()
    assert struct.unpack("<iff", payload[:12]) == (0, 0.0, 0.0)  # ConfigHeader: INV_DEPTH, params unused
    got = decode_depth(compressed_msg(COMPRESSED_DEPTH_FORMAT, payload))
    np.testing.assert_array_equal(got, depth)
    # An older publisher's format string without the codec name means png too.
    np.testing.assert_array_equal(decode_depth(compressed_msg("16UC1; compressedDepth", payload)), depth)


def test_compressed_depth_32fc1_inverse_depth() -> None:
    # compressed_depth_image_transport's 32FC1 form: inverse depth q = a / z + b quantised to uint16.
    depth = depth_mm_grid(3)
    a, b = 1000.0, -100.0  # any quantisation keeps 0 for "no reading"
    q = np.where(depth > 0, np.rint(a / np.where(depth > 0, depth, 1) + b), 0).astype(np.uint16)
    ok, png = cv2.imencode(".png", q)
    assert ok
    got = decode_depth(
        compressed_msg("32FC1; compressedDepth png", struct.pack("<iff", 0, a, b) + png.tobytes())
    )
    assert ((got == 0) == (depth == 0)).all()
    np.testing.assert_allclose(got[depth > 0], depth[depth > 0], rtol=0.01)


@pytest.mark.parametrize(
    ("msg", "match"),
    [
        (lambda: image_msg("rgb8", bytes(3 * H * W), 3 * W), "depth encoding"),
        (lambda: image_msg("16UC1", bytes(2 * H * W - 1), 2 * W), "does not fit"),
        (lambda: image_msg("16UC1", bytes(2 * H * W), W), "does not fit"),
        (
            lambda: compressed_msg("rgb8; jpeg compressed bgr8", bytes(100)),
            "compressed_depth_image_transport",
        ),
        (lambda: compressed_msg("16UC1; compressedDepth rvl", bytes(100)), "rvl"),
        (lambda: compressed_msg("8UC1; compressedDepth png", bytes(100)), "encoding"),
        (lambda: compressed_msg(COMPRESSED_DEPTH_FORMAT, bytes(8)), "truncated"),
        (lambda: compressed_msg(COMPRESSED_DEPTH_FORMAT, bytes(12) + b"not a png at all"), "no PNG"),
    ],
)
def test_bad_depth_messages_raise_bag_error(msg, match: str) -> None:
    with pytest.raises(BagError, match=match):
        decode_depth(msg())


def test_truncated_png_raises_bag_error() -> None:
    payload = encode_compressed_depth(depth_mm_grid(4)).tobytes()
    with pytest.raises(BagError, match="PNG"):
        decode_depth(compressed_msg(COMPRESSED_DEPTH_FORMAT, payload[: len(payload) // 2]))
    # An 8-bit PNG is not a 16UC1 image.
    ok, png8 = cv2.imencode(".png", np.zeros((H, W), np.uint8))
    with pytest.raises(BagError, match="16-bit"):
        decode_depth(compressed_msg(COMPRESSED_DEPTH_FORMAT, bytes(12) + png8.tobytes()))


def observations(n: int, with_depth: bool = True) -> list[Observation]:
    rng = np.random.default_rng(6)
    out = []
    for step in range(n):
        q = rng.normal(size=4)
        t = pose_from_quaternion(rng.uniform(-2, 2, 3), q / np.linalg.norm(q))
        out.append(
            Observation(
                rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
                boxes=np.zeros((0, 4), np.float32),
                instance_ids=np.zeros(0, np.int64),
                pickupable=np.zeros(0, bool),
                pose=AgentPose(1.0, 2.0, 90.0, 0.0),
                step=step,
                action="" if step == 0 else "MoveAhead",
                action_success=True,
                depth=depth_mm_grid(10 + step) if with_depth else None,
                camera_pose=t if with_depth else None,
            )
        )
    return out


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("depth_bags")
    obs = observations(3)
    out = {}
    for form in ("png", "raw", "none"):
        out[form] = write_episode_bags(
            root / form, "ep", obs, obs, {}, depth_format=form, camera_pose=form != "none",
            depth_noise={"model": "test"},
        )[0]  # fmt: skip
    return out


def test_each_depth_form_reads_back(bags: dict[str, Path]) -> None:
    expected = observations(3)
    for form in ("png", "raw"):
        phase = read_episode(bags[form])
        assert phase.has_depth and phase.has_camera_pose
        assert phase.depth_topic == (COMPRESSED_DEPTH_TOPIC if form == "png" else DEPTH_TOPIC)
        assert phase.metadata["depth_format"] == form and phase.metadata["depth_noise"] == {"model": "test"}
        assert phase.metadata["camera_pose_topic"] == CAMERA_POSE_TOPIC
        for step, obs in zip(phase.steps, expected, strict=True):
            np.testing.assert_array_equal(step.depth, obs.depth)
            np.testing.assert_allclose(step.camera_pose, obs.camera_pose, atol=1e-12)
            back = step.to_observation()
            assert back.depth is step.depth and back.camera_pose is step.camera_pose


def test_a_bag_without_depth_reads_with_none(bags: dict[str, Path]) -> None:
    phase = read_episode(bags["none"])
    assert not phase.has_depth and not phase.has_camera_pose and phase.depth_topic is None
    assert all(s.depth is None and s.camera_pose is None for s in phase.steps)
    assert phase.metadata["depth_format"] == "none" and phase.metadata["depth_topic"] is None
    with open_bag(bags["none"]) as bag:
        assert not {DEPTH_TOPIC, COMPRESSED_DEPTH_TOPIC, CAMERA_POSE_TOPIC} & set(bag.topics)


def test_writer_needs_depth_and_pose_unless_told_otherwise(tmp_path: Path) -> None:
    bare = observations(1, with_depth=False)[0]
    with pytest.raises(ValueError, match="no depth"):
        with EpisodeBagWriter(tmp_path / "a", "ep", 0) as writer:
            writer.write(bare)
    with pytest.raises(ValueError, match="camera_pose"):
        with EpisodeBagWriter(tmp_path / "b", "ep", 0, depth_format="none") as writer:
            writer.write(bare)
    with pytest.raises(ValueError, match="depth is"):
        with EpisodeBagWriter(tmp_path / "c", "ep", 0) as writer:
            obs = observations(1)[0]
            writer.write(Observation(**{**obs.__dict__, "depth": np.zeros((H + 1, W), np.float32)}))
    with pytest.raises(ValueError, match="rigid"):
        with EpisodeBagWriter(tmp_path / "d", "ep", 0) as writer:
            obs = observations(1)[0]
            writer.write(Observation(**{**obs.__dict__, "camera_pose": 2 * np.eye(4)}))
    with pytest.raises(ValueError, match="depth_format"):
        EpisodeBagWriter(tmp_path / "e", "ep", 0, depth_format="jpeg")  # type: ignore[arg-type]
    with EpisodeBagWriter(tmp_path / "f", "ep", 0, depth_format="none", camera_pose=False) as writer:
        writer.write(bare)
    assert read_episode(tmp_path / "f").steps[0].depth is None


def test_corrupt_depth_in_a_bag_is_a_bag_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    obs = observations(2)
    store = csr_typestore()
    path = tmp_path / "bad"
    with EpisodeBagWriter(path, "ep", 0) as writer:
        writer.write(obs[0])
        # Corrupt the PNG the writer is about to store: only the payload's first bytes after the header.
        real = episode_bag.depth_msg

        def broken(t: object, stamp_ns: int, depth: np.ndarray, depth_format: str) -> object:
            msg = real(t, stamp_ns, depth, depth_format)
            data = np.array(msg.data, copy=True)
            data[12:20] = 0
            return store.types["sensor_msgs/msg/CompressedImage"](
                header=msg.header, format=msg.format, data=data
            )

        monkeypatch.setattr(episode_bag, "depth_msg", broken)
        writer.write(obs[1], end_of_phase=True)
    with pytest.raises(BagError, match="compressedDepth.*no PNG"):
        read_episode(path)


def test_independent_mcap_reader_sees_the_new_topics(bags: dict[str, Path]) -> None:
    pytest.importorskip("mcap")
    decoder_module = pytest.importorskip("mcap_ros2.decoder")
    from mcap.reader import make_reader

    (mcap_file,) = bags["png"].glob("*.mcap")
    seen: dict[str, list] = {}
    with open(mcap_file, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[decoder_module.DecoderFactory()])
        for _, channel, _, msg in reader.iter_decoded_messages():
            seen.setdefault(channel.topic, []).append(msg)
    assert len(seen[COMPRESSED_DEPTH_TOPIC]) == 3 and len(seen[CAMERA_POSE_TOPIC]) == 3
    depth = seen[COMPRESSED_DEPTH_TOPIC][0]
    assert depth.format == COMPRESSED_DEPTH_FORMAT and bytes(depth.data)[12:16] == b"\x89PNG"
    assert seen[CAMERA_POSE_TOPIC][0].header.frame_id == "map"
