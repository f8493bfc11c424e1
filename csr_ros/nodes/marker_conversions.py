"""The map_markers node's conversions: what it reads of a SceneGraph and a ChangeReport message (the plain
inputs of csr_ros.viz.markers) and the visualization_msgs/MarkerArray it publishes."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from csr_msgs.msg import ChangeReport as ChangeReportMsg
from csr_msgs.msg import SceneGraph as SceneGraphMsg
from geometry_msgs.msg import Point, Pose, Quaternion, Vector3
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from csr_ros.viz.markers import ADD, GraphNodes, MarkerSpec, Move


def graph_nodes_from_msg(msg: SceneGraphMsg) -> GraphNodes:
    """The nodes (ids, positions, validity, extents) and edges of a scene graph snapshot; the features and
    views are not read. ValueError for a graph whose node ids repeat."""
    nodes = msg.nodes
    return GraphNodes(
        ids=np.array([n.id for n in nodes], np.int64),
        positions=np.array([(n.position.x, n.position.y, n.position.z) for n in nodes], np.float64),
        valid=np.array([n.position_valid for n in nodes], bool),
        extents=np.array([n.extent for n in nodes], np.float64),
        edges=np.array([(e.source_id, e.target_id) for e in msg.edges], np.int64),
    )


def moves_from_msg(msg: ChangeReportMsg) -> list[Move]:
    """The matched pairs the report flags as moved, with their positions where the report has them."""
    out = []
    for m in msg.matches:
        if m.moved:
            w, u = m.walkthrough_position, m.unshuffle_position
            known = bool(m.positions_valid) and all(np.isfinite([w.x, w.y, w.z, u.x, u.y, u.z]))
            start, end = ((w.x, w.y, w.z), (u.x, u.y, u.z)) if known else (None, None)
            out.append(Move(int(m.walkthrough_node_id), int(m.unshuffle_node_id), start, end))
    return out


def marker_to_msg(spec: MarkerSpec, header: Header) -> Marker:
    msg = Marker(header=header, ns=spec.ns, id=int(spec.id), type=int(spec.type), action=int(spec.action))
    if spec.action != ADD:
        return msg
    x, y, z = spec.position
    msg.pose = Pose(position=Point(x=float(x), y=float(y), z=float(z)), orientation=Quaternion(w=1.0))
    msg.scale = Vector3(x=float(spec.scale[0]), y=float(spec.scale[1]), z=float(spec.scale[2]))
    r, g, b, a = (float(c) for c in spec.color)
    msg.color = ColorRGBA(r=r, g=g, b=b, a=a)
    msg.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in spec.points]
    msg.text = spec.text
    return msg


def marker_array_to_msg(specs: Sequence[MarkerSpec], header: Header) -> MarkerArray:
    """Every marker with the one header (frame and stamp)."""
    return MarkerArray(markers=[marker_to_msg(s, header) for s in specs])
