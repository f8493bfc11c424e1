"""Change detection between the walkthrough and the unshuffle scene graphs (CSR, Sec. 4).

Objects are matched across the two trajectories by Hungarian matching (maximise) of the cosine between their
OBJECT features (the between-trajectory encoder), a match iff sim > object_match_threshold strictly. A matched
object is flagged as moved iff the cosine between its SCENE node features (the within-trajectory encoder,
which encodes the object in its context) is < moved_threshold strictly.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from csr_ros.core.scene_graph import SceneGraph, hungarian_match, validate_threshold

__all__ = ["ChangeReport", "MatchedPair", "detect_changes"]


@dataclass(frozen=True)
class MatchedPair:
    """One object matched across the trajectories."""

    walkthrough_node: int
    unshuffle_node: int
    object_similarity: float
    scene_similarity: float
    moved: bool


@dataclass
class ChangeReport:
    """Result of `detect_changes`. Lists of node ids are sorted ascending."""

    matches: list[MatchedPair] = field(default_factory=list)
    unmatched_walkthrough: list[int] = field(default_factory=list)
    unmatched_unshuffle: list[int] = field(default_factory=list)
    object_match_threshold: float = 0.4
    moved_threshold: float = 0.8

    @property
    def moved(self) -> list[MatchedPair]:
        """The matched pairs flagged as moved."""
        return [m for m in self.matches if m.moved]


def detect_changes(
    walkthrough: SceneGraph,
    unshuffle: SceneGraph,
    object_match_threshold: float = 0.4,
    moved_threshold: float = 0.8,
    object_matching: np.ndarray | None = None,
) -> ChangeReport:
    """Match the objects of two graphs and flag the matched ones whose scene feature changed.

    object_matching: an oracle's matching instead of the Hungarian one (the evaluation's ground-truth
    matching): per walkthrough node an unshuffle node id or -1, no unshuffle id twice.
    """
    object_match_threshold = validate_threshold(object_match_threshold, "object_match_threshold")
    moved_threshold = validate_threshold(moved_threshold, "moved_threshold")
    if (
        walkthrough.feature_dim != unshuffle.feature_dim
        or walkthrough.object_feature_dim != unshuffle.object_feature_dim
    ):
        raise ValueError(
            f"graph dims differ: walkthrough (L={walkthrough.feature_dim}, "
            f"Lo={walkthrough.object_feature_dim}) vs unshuffle (L={unshuffle.feature_dim}, "
            f"Lo={unshuffle.object_feature_dim})"
        )
    w_obj = walkthrough.object_features
    u_obj = unshuffle.object_features
    similarity = w_obj @ u_obj.T  # (Nw, Nu); an empty operand gives an empty matrix
    if object_matching is None:
        assignment, obj_sims = hungarian_match(similarity, object_match_threshold)
    else:
        assignment = np.asarray(object_matching)
        pairs = assignment[assignment >= 0]
        if (
            assignment.shape != (walkthrough.num_nodes,)
            or assignment.dtype.kind not in "iu"
            or (assignment < -1).any()
            or (pairs >= unshuffle.num_nodes).any()
            or np.unique(pairs).size != pairs.size
        ):
            raise ValueError(
                f"object_matching must give each of the {walkthrough.num_nodes} walkthrough nodes a distinct "
                f"unshuffle node below {unshuffle.num_nodes} or -1"
            )
        assignment = assignment.astype(np.int64)
        obj_sims = np.full(assignment.shape, np.nan, np.float32)
        rows = np.flatnonzero(assignment >= 0)
        obj_sims[rows] = similarity[rows, assignment[rows]]

    w_rows = np.flatnonzero(assignment >= 0)  # ascending: matches come out sorted by walkthrough node
    u_rows = assignment[w_rows]
    w_scene = walkthrough.node_features[w_rows]
    u_scene = unshuffle.node_features[u_rows]
    scene_sims = np.einsum("ij,ij->i", w_scene, u_scene).astype(np.float32)
    matches = [
        MatchedPair(
            walkthrough_node=int(w),
            unshuffle_node=int(u),
            object_similarity=float(obj_sims[w]),
            scene_similarity=float(s),
            # float64 comparison against the exact threshold, as for matching
            moved=bool(float(s) < moved_threshold),
        )
        for w, u, s in zip(w_rows.tolist(), u_rows.tolist(), scene_sims, strict=True)
    ]
    matched_u = np.zeros(unshuffle.num_nodes, dtype=bool)
    matched_u[u_rows] = True
    return ChangeReport(
        matches=matches,
        unmatched_walkthrough=np.flatnonzero(assignment < 0).tolist(),
        unmatched_unshuffle=np.flatnonzero(~matched_u).tolist(),
        object_match_threshold=object_match_threshold,
        moved_threshold=moved_threshold,
    )
