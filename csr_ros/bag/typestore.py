"""The rosbags typestore used to write and read csr bags: ROS 2 Jazzy's types plus every csr_msgs message.

The csr_msgs definitions are read from an installed interface package (``share/csr_msgs/msg`` under each
``AMENT_PREFIX_PATH`` entry, then under ``sys.prefix``) and, failing that, from the repository's
``msg_defs/msg``. The installed copy comes first because it is what rclpy uses: the RIHS01 type hashes that
rosbags computes from it then equal rosidl's, so bags carry the hashes ROS 2 expects.
"""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

PACKAGE = "csr_msgs"
_REPO_MSG_DIR = Path(__file__).resolve().parents[2] / "msg_defs" / "msg"


def csr_msg_dirs() -> list[Path]:
    """Candidate csr_msgs .msg directories, most authoritative first (only existing ones)."""
    prefixes = [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    prefixes.append(Path(sys.prefix))
    candidates = [prefix / "share" / PACKAGE / "msg" for prefix in prefixes] + [_REPO_MSG_DIR]
    seen: set[Path] = set()
    found = []
    for directory in candidates:
        if directory not in seen and any(directory.glob("*.msg")):
            found.append(directory)
        seen.add(directory)
    return found


def csr_msg_dir() -> Path:
    """The directory the csr typestore reads its .msg files from."""
    dirs = csr_msg_dirs()
    if not dirs:
        raise FileNotFoundError(
            f"no csr_msgs .msg files found: looked in share/{PACKAGE}/msg under AMENT_PREFIX_PATH and "
            f"{sys.prefix}, and in {_REPO_MSG_DIR}"
        )
    return dirs[0]


@functools.cache
def csr_typestore() -> Typestore:
    """ROS 2 Jazzy typestore with all csr_msgs/msg types registered (built once; do not mutate it)."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for path in sorted(csr_msg_dir().glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(encoding="utf-8"), f"{PACKAGE}/msg/{path.stem}"))
    store.register(types)
    return store
