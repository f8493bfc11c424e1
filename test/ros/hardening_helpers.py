"""Shared by the hardening and fuzz tests of the perception nodes: hostile images, peak memory of a node
process, and hypothesis strategies that build any ROS message type from its field list."""

from __future__ import annotations

import functools
import importlib
import re
import struct
import zlib
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from hypothesis import strategies as st

from test.ros_helpers import RELIABLE, NodeProcess, node_command, processes, ros_peer


def header(stamp_ns: int, frame: str = "camera"):  # noqa: ANN201
    from csr_ros.nodes.conversions import make_header

    return make_header(stamp_ns, frame)


def compressed(stamp_ns: int, data: bytes, fmt: str = "png"):  # noqa: ANN201
    from sensor_msgs.msg import CompressedImage

    return CompressedImage(header=header(stamp_ns), format=fmt, data=data)


def raw(stamp_ns: int, height: int, width: int, data: bytes | None = None, encoding: str = "rgb8"):  # noqa: ANN201
    from sensor_msgs.msg import Image

    data = bytes(height * width * 3) if data is None else data
    return Image(header=header(stamp_ns), height=height, width=width, encoding=encoding, step=width * 3,
                 data=data)  # fmt: skip


def scene_rgb(seed: int = 0, size: int = 224) -> np.ndarray:
    """A frame with a few coloured rectangles (something object-like to detect and encode)."""
    rng = np.random.default_rng(seed)
    rgb = np.full((size, size, 3), 90, np.uint8)
    for _ in range(4):
        x, y = rng.integers(0, size - 60, 2)
        rgb[y : y + 50, x : x + 50] = rng.integers(0, 255, 3)
    return rgb


def png(rgb: np.ndarray) -> bytes:
    return cv2.imencode(".png", rgb)[1].tobytes()


@functools.cache
def png_bomb(width: int = 20000, height: int = 20000) -> bytes:
    """A small PNG (black rows, deflated) whose header says width x height: decoding takes w * h * 3 bytes."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    deflate, rows = zlib.compressobj(9), b"\x00" * (width * 3 + 1) * min(height, 100)
    idat = b"".join(deflate.compress(rows) for _ in range(height // 100))
    idat += deflate.compress(rows[: (width * 3 + 1) * (height % 100)]) + deflate.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def jpeg_bomb(width: int = 20000, height: int = 20000) -> bytes:
    """A 631-byte JPEG (a 16 x 16 one whose frame header says width x height): OpenCV decodes the truncated
    scan into a full width x height image (2.3 GB at 20000 x 20000). Unlike the 1.17 MB PNG bomb it passes a
    best-effort subscription, which loses messages of more than about 512 kB on these wheels' Fast DDS."""
    data = bytearray(cv2.imencode(".jpg", np.zeros((16, 16, 3), np.uint8))[1].tobytes())
    i = 2
    while data[i + 1] not in (0xC0, 0xC2):  # baseline or progressive frame header
        i += 2 + ((data[i + 2] << 8) | data[i + 3])
    data[i + 5 : i + 9] = struct.pack(">HH", height, width)
    return bytes(data)


def detections(stamp_ns: int, n: int, width: int = 224, height: int = 224, seed: int = 0):  # noqa: ANN201
    """n boxes of random position and score, valid inside a width x height image."""
    from csr_ros.nodes.conversions import detections_to_msg

    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, [width - 20, height - 20], (n, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(10, 20, (n, 2))], axis=1)
    scores = rng.uniform(0.3, 1.0, n)
    return detections_to_msg(boxes, header(stamp_ns), width, height, scores=scores)


def peak_rss_mb(proc: NodeProcess) -> float:
    """The process's peak resident memory so far (VmHWM), in MiB."""
    status = open(f"/proc/{proc.proc.pid}/status").read()  # noqa: SIM115 - /proc, read at once
    return int(re.search(r"VmHWM:\s+(\d+) kB", status)[1]) / 1024


def send_until_logged(peer: Any, publisher: Any, msg: Any, proc: NodeProcess, pattern: str) -> None:
    """Publish `msg` until `proc` logs `pattern` (a best-effort subscriber may drop one)."""
    logged = lambda: re.search(pattern, proc.log()) is not None  # noqa: E731
    assert peer.publish_until(publisher, msg, logged, timeout=10.0), proc.log()


def assert_alive(proc: NodeProcess) -> None:
    assert proc.proc.poll() is None, f"{proc.name} exited ({proc.proc.returncode}):\n{proc.log()}"


def _publisher_qos(kind: type) -> Any:
    """Snapshots (graphs, change reports) go transient local, as the nodes take them; the rest reliable."""
    from csr_msgs.msg import ChangeReport, SceneGraph, StateGraph

    from csr_ros.nodes.common import SNAPSHOT_QOS

    return SNAPSHOT_QOS if kind in (ChangeReport, SceneGraph, StateGraph) else RELIABLE


@contextmanager
def node_with_peer(
    env: dict[str, str],
    log_dir: Path,
    node: str,
    params: Sequence[str],
    publish: Sequence[tuple[type, str]],
    listen: tuple[type, str, Any] | None = None,
) -> Iterator[tuple[NodeProcess, Any, list, list]]:
    """One node process (up once it logs its '->' line) and a test peer with a publisher per (type, topic) of
    `publish` and, for `listen` (type, topic, qos), a subscription collecting into a list; all connected.
    Yields (process, peer, received, publishers)."""
    with processes(env, log_dir) as start:
        proc = start(node, node_command(node, *params))
        proc.wait_for_log(r"->")
        with ros_peer(env) as peer:
            got: list = []
            subs = (
                []
                if listen is None
                else [peer.create_subscription(listen[0], listen[1], got.append, listen[2])]
            )
            pubs = [peer.create_publisher(kind, topic, _publisher_qos(kind)) for kind, topic in publish]
            assert peer.wait_connected(*pubs, *subs)
            yield proc, peer, got, pubs


# ------------------------------------------------------------------------------ hypothesis strategies

_INTS = {
    "int8": 8, "uint8": 8, "byte": 8, "char": 8, "octet": 8, "int16": 16, "uint16": 16, "int32": 32,
    "uint32": 32, "int64": 64, "uint64": 64,
}  # fmt: skip
# Values at the edges of each field, drawn as often as random ones.
_EDGE_INTS = [0, 1, 2, 3, 4, 7, 8, 255, 1000, 2**31 - 1]
_EDGE_FLOATS = [0.0, -0.0, 1.0, -1.0, 0.5, 224.0, 1e9, -1e9, float("nan"), float("inf"), float("-inf")]
IMAGE_ENCODINGS = ["rgb8", "bgr8", "rgba8", "bgra8", "mono8", "16UC1", "32FC1", "yuv422", "", "rgb16"]
COMPRESSED_FORMATS = ["png", "jpeg", "rgb8; jpeg compressed bgr8", "16UC1; compressedDepth png", "", "x"]


def _int(kind: str) -> st.SearchStrategy[int]:
    bits = _INTS[kind]
    lo, hi = (0, 2**bits - 1) if kind.startswith("u") or kind in ("byte", "char", "octet") else (
        -(2 ** (bits - 1)), 2 ** (bits - 1) - 1)  # fmt: skip
    edges = [v for v in (*_EDGE_INTS, lo, hi, -1) if lo <= v <= hi]
    return st.one_of(st.sampled_from(edges), st.integers(lo, hi))


def _float(kind: str) -> st.SearchStrategy[float]:
    width = 32 if kind == "float" else 64
    return st.one_of(st.sampled_from(_EDGE_FLOATS), st.floats(width=width))


def _payload() -> st.SearchStrategy[bytes]:
    """Image payloads: random bytes, truncated or lying PNG/JPEG headers, tiny or huge declared sizes."""
    small = st.builds(
        lambda h, w, seed, ext: cv2.imencode(ext, np.random.default_rng(seed).integers(0, 255, (h, w, 3),
                                             dtype=np.uint8))[1].tobytes(),
        st.integers(1, 40), st.integers(1, 40), st.integers(0, 99), st.sampled_from([".png", ".jpg"]),
    )  # fmt: skip
    lying = st.builds(
        lambda w, h, cut: png_bomb(1, 1)[:16] + struct.pack(">II", w, h) + png_bomb(1, 1)[24:cut],
        st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1), st.integers(24, 80),
    )  # fmt: skip
    truncated = small.flatmap(lambda b: st.integers(0, len(b)).map(lambda k: b[:k]))
    prefixes = st.sampled_from([b"", b"\xff\xd8", b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff\xc0\x00\x02"])
    return st.one_of(st.binary(max_size=64), small, lying, truncated, prefixes)


def _stamp() -> st.SearchStrategy[Any]:
    """Stamps from a few values (so that streams pair by stamp), and random ones."""
    from builtin_interfaces.msg import Time

    sec = st.one_of(st.sampled_from([0, 1, 2]), st.integers(-(2**31), 2**31 - 1))
    nanosec = st.one_of(st.sampled_from([0, 1000]), st.integers(0, 2**32 - 1))
    return st.builds(Time, sec=sec, nanosec=nanosec)


def _text() -> st.SearchStrategy[str]:
    return st.one_of(st.sampled_from(["", "a", "ep", "../x", "ü"]), st.text(max_size=12))


def _field(kind: str, name: str, depth: int, max_len: int) -> st.SearchStrategy[Any]:
    sequence = re.fullmatch(r"sequence<([^,>]+)(?:, (\d+))?>", kind)
    array = re.fullmatch(r"(.+)\[(\d+)\]", kind)
    if (sequence or array) and (sequence or array)[1] in ("uint8", "octet", "byte"):
        if name == "data":
            return _payload()
        n = int((sequence or array)[2] or max_len)
        return st.binary(min_size=0 if sequence else n, max_size=n)
    if sequence:
        bound = min(int(sequence[2] or max_len), max_len)
        return st.lists(_field(sequence[1], name, depth + 1, max_len), max_size=bound)
    if array:
        n = int(array[2])
        return st.lists(_field(array[1], name, depth + 1, max_len), min_size=n, max_size=n)
    if kind in _INTS:
        return _int(kind)
    if kind in ("float", "double"):
        return _float(kind)
    if kind == "boolean":
        return st.booleans()
    if kind.startswith("string") or kind.startswith("wstring"):
        if name == "encoding":
            return st.one_of(st.sampled_from(IMAGE_ENCODINGS), _text())
        if name == "format":
            return st.one_of(st.sampled_from(COMPRESSED_FORMATS), _text())
        return _text()
    if kind == "builtin_interfaces/Time":
        return _stamp()
    package, _, type_name = kind.partition("/")
    return message(getattr(importlib.import_module(f"{package}.msg"), type_name), depth + 1, max_len)


def message(cls: type, depth: int = 0, max_len: int = 4) -> st.SearchStrategy[Any]:
    """Any message of ROS type `cls`: every field drawn from its type (edge values, NaN/inf, random sizes and
    encodings, lying image headers); sequences at most `max_len` long; nested messages below depth 3 left at
    their defaults."""
    if depth > 3:
        return st.just(cls())
    fields = {
        name: _field(kind, name, depth, max_len) for name, kind in cls.get_fields_and_field_types().items()
    }
    # Image sizes: mostly small, so that a consistent image is likely; the edges come from _int.
    for name in ("height", "width", "step"):
        if name in fields:
            fields[name] = st.one_of(st.integers(0, 48), fields[name])
    return st.fixed_dictionaries(fields).map(lambda values: cls(**values))
