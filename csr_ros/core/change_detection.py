"""Change detection between the walkthrough and the unshuffle scene graphs (CSR, Sec. 4, and 3D grounding).

Two rules decide what moved:

- "scene-feature" (the paper's, and the fallback when either graph has no positions): objects are matched
  across the trajectories by Hungarian matching (maximise) of the cosine between their OBJECT features (the
  between-trajectory encoder), a match iff sim > object_match_threshold strictly; a matched object moved iff
  the cosine between its SCENE node features is < moved_threshold strictly.
- "geometric" (`ChangeGeometry`, when both graphs have node positions):
  1. objects are matched by object features plus position: cos - distance_weight * distance, a pair refused
     when farther apart than the gate max(gate_m, gate_extent_factor * the smaller extent) (an object that
     went far is not the same object "in place") or when one's extent is more than max_extent_ratio times
     the other's (an object is not the furniture it stood on); the assignment maximises that score, and a
     pair matches when its object cosine is above in_place_threshold (the paper's 0.4 would take any
     neighbour; the defaults were calibrated for object features that carry the colour signature,
     csr_ros.model.colour_signature) and its scene cosine above in_place_scene_threshold (an object often
     lands where a look-alike stood);
  2. a matched object moved when its displacement is above moved_distance_m + moved_extent_factor * extent;
  3. an unmatched walkthrough object has gone from its place only if that place was actually seen in the
     unshuffle (at least min_place_views views whose depth there is not nearer than the place, see
     `geometry.place_views`), at least min_free_fraction of those views saw free space there (the depth read
     beyond the place by free_margin_m + free_extent_factor * extent: the object no longer stands in the
     way; an object still there reads at its surface, whatever the detector and encoder made of it) and no
     movable unshuffle object like it
     (object cosine above occupied_threshold) stands within its gate, unless at least gone_clear_fraction of
     those views saw the place free (a place its views saw free that often is empty, whatever look-alike
     stands within the gate; with one view, that view decides); an occluded or unvisited place is no
     evidence. Unmatched unshuffle objects "appeared" by the same
     test against the walkthrough views (appeared_clear_fraction). With arrival_explains_occupied, a
     walkthrough place seen but never free is evidence too when an unshuffle object that appeared, and looks
     unlike it, stands within both their gates (one object moved onto the place of another that moved away);
  4. the gone and the appeared are paired by object features (Hungarian, above pair_threshold) into moves,
     first those seen at least pair_min_observations times, then the rest with what is left (a one-view
     node, often boxes on no object, must not take a well-seen object's partner by a higher cosine);
  5. two moves whose walkthrough places and unshuffle places both lie within duplicate_move_m of each other,
     and whose nodes look like each other's partners (object cosine above pair_threshold), are one object
     mapped as two nodes in each phase: the better pair is kept (well seen first, then the higher cosine)
     and the other's nodes are left unmatched (else the executor lifts whatever stands at the restored
     object's place).
  Two nodes of one phase seen in one frame are two objects (the graph's edges). So a node of the other phase
  that stands more than claim_margin_m nearer a look-alike of such a neighbour than the candidate is that
  neighbour's: it is no in-place partner of the candidate and keeps no place of it occupied (`_claimed`).
  Objects larger than max_movable_extent_m (furniture) and nodes seen fewer than min_observations times are
  never called gone or appeared; nodes seen fewer than min_occupier_observations times keep no place
  occupied. A matched pair where either position is missing falls back to the scene-feature rule for its
  moved flag.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np
from scipy.optimize import linear_sum_assignment

from csr_ros.core.geometry import place_views
from csr_ros.core.matching import hungarian_match, validate_threshold
from csr_ros.core.params import param
from csr_ros.core.scene_graph import SceneGraph

__all__ = [
    "EVIDENCE_DISPLACED",
    "EVIDENCE_GONE_APPEARED",
    "EVIDENCE_SCENE_FEATURE",
    "ChangeConfig",
    "ChangeGeometry",
    "ChangeReport",
    "MatchedPair",
    "detect_changes",
]

EVIDENCE_SCENE_FEATURE = "scene-feature"  # matched; moved by the scene-feature cosine (the paper's rule)
EVIDENCE_DISPLACED = "displaced"  # matched in place; moved by its 3D displacement
EVIDENCE_GONE_APPEARED = "gone-appeared"  # gone from a place seen empty, paired with one that appeared
_REFUSED = -1e3


@dataclass(frozen=True)
class ChangeGeometry:
    """Parameters of the geometric rule (module docstring), calibrated on val episodes with calibrate_geometry
    (docs/results.md)."""

    distance_weight: float = param(0.5, "in-place matching: score lost per metre between the two positions")
    gate_m: float = param(
        0.25,
        "in-place matching: objects farther apart than max(gate_m, gate_extent_factor * extent) are not one "
        "object in place (m)",
    )
    gate_extent_factor: float = param(0.5, "the in-place gate grows with the object's extent")
    moved_distance_m: float = param(
        0.3, "a matched object moved when its displacement exceeds this + moved_extent_factor * extent (m)"
    )
    moved_extent_factor: float = param(
        0.25, "large objects' positions spread more: the moved distance grows with the extent"
    )
    min_place_views: int = param(
        1, "views of the other phase that must have seen a place empty for gone/appeared"
    )
    visibility_tolerance_m: float = param(
        0.1,
        "a place is seen when the depth there is no nearer than it minus this plus visibility_extent_factor "
        "* extent (m)",
    )
    visibility_extent_factor: float = param(0.5, "the visibility tolerance grows with the object's extent")
    free_margin_m: float = param(
        0.05,
        "a view saw a place free when its depth there reads farther than the place by this plus "
        "free_extent_factor * extent (m)",
    )
    free_extent_factor: float = param(
        0.0, "the free-space margin grows with the object's extent (its far side is that much behind)"
    )
    min_free_fraction: float = param(
        0.15,
        "gone/appeared needs at least this fraction of the views that saw the place to have seen it free (0: "
        "seen is enough)",
    )
    max_movable_extent_m: float = param(
        1.2, "objects larger than this (furniture) are never called moved (m)"
    )
    min_observations: int = param(1, "nodes seen fewer times are never called gone or appeared")
    max_extent_ratio: float = param(
        2.5,
        "in-place matching: two nodes whose extents differ by more than this factor are two objects (an "
        "object matched in place to the furniture it stood on: 3x; the same object across the phases: within "
        "2x on val; inf: off)",
    )
    min_occupier_observations: int = param(
        1,
        "nodes seen fewer times do not keep a look-alike's place occupied (2: a spurious one-view detection "
        "near an object's old place does not hide that it left; 1 keeps the real sample's false alarms "
        "within budget)",
    )
    in_place_threshold: float = param(
        0.7,
        "in-place matching: an object pair within the gate matches above this object cosine (with the colour "
        "signature at weight 0.5, different objects 0.45 +- 0.2, one object 0.8-1)",
    )
    in_place_scene_threshold: float = param(
        0.0,
        "in-place matching: the pair's scene cosine must exceed this too (a look-alike that took the place "
        "is another object: one object 0.8 +- 0.1, two 0.3 +- 0.2)",
    )
    pair_threshold: float = param(
        0.55, "gone and appeared objects pair into a move above this object-feature cosine"
    )
    pair_min_observations: int = param(
        2,
        "gone and appeared nodes seen at least this often are paired first, the others then with what is "
        "left (1: all at once)",
    )
    occupied_threshold: float = param(
        0.65, "a place is still occupied when a look-alike above this object cosine stands there"
    )
    gone_clear_fraction: float = param(
        0.85,
        "a look-alike beside a walkthrough object's place does not keep it occupied once at least this "
        "fraction of the unshuffle views that saw the place saw it free (that often seen free: empty, "
        "whatever stands within the gate; inf: it always does)",
    )
    appeared_clear_fraction: float = param(
        math.inf,
        "the same for an unshuffle object's place, against the walkthrough views (inf, the default: a "
        "look-alike always keeps it occupied; on the real sample every place it cleared was a false alarm)",
    )
    duplicate_move_m: float = param(
        0.25,
        "two gone-appeared moves whose walkthrough places and unshuffle places are each within this of one "
        "another, and whose nodes look like each other's partners (above pair_threshold), are one object "
        "seen as two nodes in both phases: only the better pair is kept (m; 0: off)",
    )
    arrival_explains_occupied: bool = param(
        True,
        "a walkthrough place that reads occupied in the unshuffle counts as seen without its object when an "
        "unshuffle object that appeared there (within both their gates), and looks unlike it (object cosine "
        "at most occupied_threshold), stands in the way: one object moved onto the place of another that "
        "moved away",
    )
    arrival_scene_threshold: float = param(
        0.9,
        "arrival_explains_occupied: what arrived counts only when its scene cosine with the candidate is at "
        "most this too (the same object 0.8 +- 0.1; on val an object that took another's place scored 0.8, "
        "in the demo room one object across the phases 0.95)",
    )
    claim_margin_m: float = param(
        math.inf,
        "an object of the other phase nearer than this to a look-alike seen beside the candidate (in one "
        "frame: another object) than to the candidate is that one's: it neither matches the candidate in "
        "place nor keeps its place occupied (m; inf, the default: off, since a detector that cuts one object "
        "into fragments sees them in one frame)",
    )

    def __post_init__(self) -> None:
        for name in (
            "distance_weight", "gate_m", "gate_extent_factor", "moved_distance_m", "moved_extent_factor",
            "visibility_tolerance_m", "visibility_extent_factor", "free_margin_m", "free_extent_factor",
            "max_movable_extent_m", "duplicate_move_m",
        ):  # fmt: skip
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
                raise ValueError(f"change geometry {name} must be a finite number >= 0, got {v!r}")
        v = self.max_extent_ratio
        if isinstance(v, bool) or not isinstance(v, int | float) or math.isnan(v) or v < 1:
            raise ValueError(f"change geometry max_extent_ratio must be a number >= 1 (inf: off), got {v!r}")
        v = self.claim_margin_m
        if isinstance(v, bool) or not isinstance(v, int | float) or math.isnan(v) or v < 0:
            raise ValueError(f"change geometry claim_margin_m must be a number >= 0 (inf: off), got {v!r}")
        for name in (
            "min_place_views", "min_observations", "min_occupier_observations", "pair_min_observations",
        ):  # fmt: skip
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"change geometry {name} must be an integer >= 0, got {v!r}")
        validate_threshold(self.pair_threshold, "pair_threshold")
        validate_threshold(self.in_place_threshold, "in_place_threshold")
        validate_threshold(self.in_place_scene_threshold, "in_place_scene_threshold")
        validate_threshold(self.occupied_threshold, "occupied_threshold")
        validate_threshold(self.arrival_scene_threshold, "arrival_scene_threshold")
        f = self.min_free_fraction
        if isinstance(f, bool) or not isinstance(f, int | float) or not 0 <= f <= 1:
            raise ValueError(f"change geometry min_free_fraction must be a number in [0, 1], got {f!r}")
        for name in ("gone_clear_fraction", "appeared_clear_fraction"):
            f = getattr(self, name)
            if isinstance(f, bool) or not isinstance(f, int | float) or math.isnan(f) or f < 0:
                raise ValueError(f"change geometry {name} must be a number >= 0 (inf: off), got {f!r}")


@dataclass(frozen=True)
class ChangeConfig(ChangeGeometry):
    """The change detector's algorithm parameters: the scene-feature rule's thresholds (CSR Sec. 4, the
    paper's values) and, with use_geometry, the geometric rule's (the fields it inherits from
    `ChangeGeometry`). With the shipped encoders calibrate_thresholds chose 0.8 / 0.97 for the scene-feature
    rule (docs/encoders.md, thresholds); the paper's 0.4 / 0.8 stay the defaults."""

    object_match_threshold: float = param(
        0.4,
        "walkthrough and unshuffle nodes are one object when their object-feature cosine is strictly above "
        "this",
    )
    moved_threshold: float = param(
        0.8, "a matched object moved when its scene-node cosine is strictly below this"
    )
    use_geometry: bool = param(
        True,
        "with node positions in both graphs, decide by 3D displacement and visibility (false: the paper's "
        "scene-feature rule only)",
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        validate_threshold(self.object_match_threshold, "object_match_threshold")
        validate_threshold(self.moved_threshold, "moved_threshold")

    def geometry(self) -> ChangeGeometry | None:
        """The geometric rule's parameters, or None when use_geometry is off."""
        if not self.use_geometry:
            return None
        return ChangeGeometry(**{f.name: getattr(self, f.name) for f in fields(ChangeGeometry)})


@dataclass(frozen=True)
class MatchedPair:
    """One object matched across the trajectories.

    Positions are room-frame (3,) arrays, None without depth; displacement is NaN then. place views:
    walkthrough_place_views = unshuffle views that saw the walkthrough place, unshuffle_place_views =
    walkthrough views that saw the unshuffle place; the free views are those of them that saw free space
    there (all counted for gone/appeared pairs; -1 = not counted).
    """

    walkthrough_node: int
    unshuffle_node: int
    object_similarity: float
    scene_similarity: float
    moved: bool
    evidence: str = EVIDENCE_SCENE_FEATURE
    walkthrough_position: np.ndarray | None = None
    unshuffle_position: np.ndarray | None = None
    displacement: float = math.nan
    walkthrough_place_views: int = -1
    unshuffle_place_views: int = -1
    walkthrough_free_views: int = -1
    unshuffle_free_views: int = -1


@dataclass
class ChangeReport:
    """Result of `detect_changes`. Lists of node ids are sorted ascending.

    gone: walkthrough nodes whose place was seen empty but which were paired with nothing; appeared: the same
    for unshuffle nodes (both empty under the scene-feature rule).
    """

    matches: list[MatchedPair] = field(default_factory=list)
    unmatched_walkthrough: list[int] = field(default_factory=list)
    unmatched_unshuffle: list[int] = field(default_factory=list)
    object_match_threshold: float = ChangeConfig.object_match_threshold
    moved_threshold: float = ChangeConfig.moved_threshold
    method: str = EVIDENCE_SCENE_FEATURE
    gone: list[int] = field(default_factory=list)
    appeared: list[int] = field(default_factory=list)

    @property
    def moved(self) -> list[MatchedPair]:
        """The matched pairs flagged as moved."""
        return [m for m in self.matches if m.moved]


def _check_oracle(matching: np.ndarray, n_w: int, n_u: int) -> np.ndarray:
    assignment = np.asarray(matching)
    pairs = assignment[assignment >= 0]
    if (
        assignment.shape != (n_w,)
        or assignment.dtype.kind not in "iu"
        or (assignment < -1).any()
        or (pairs >= n_u).any()
        or np.unique(pairs).size != pairs.size
    ):
        raise ValueError(
            f"object_matching must give each of the {n_w} walkthrough nodes a distinct unshuffle node below "
            f"{n_u} or -1"
        )
    return assignment.astype(np.int64)


def detect_changes(
    walkthrough: SceneGraph,
    unshuffle: SceneGraph,
    object_match_threshold: float = ChangeConfig.object_match_threshold,
    moved_threshold: float = ChangeConfig.moved_threshold,
    object_matching: np.ndarray | None = None,
    geometry: ChangeGeometry | None = None,
) -> ChangeReport:
    """Match the objects of two graphs and say which moved (module docstring).

    object_matching: an oracle's matching instead of the inferred one (the evaluation's ground-truth
    matching): per walkthrough node an unshuffle node id or -1, no unshuffle id twice; with geometry, the
    moved flag then comes from the displacement. geometry: the geometric rule's parameters (None: the paper's
    scene-feature rule); used only when both graphs have node positions.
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
    similarity = walkthrough.object_features @ unshuffle.object_features.T  # (Nw, Nu)
    wv, uv = walkthrough.position_valid, unshuffle.position_valid
    if geometry is not None and wv.any() and uv.any():
        return _geometric(walkthrough, unshuffle, similarity, object_match_threshold, moved_threshold,
                          object_matching, geometry)  # fmt: skip
    if object_matching is None:
        assignment, _ = hungarian_match(similarity, object_match_threshold)
    else:
        assignment = _check_oracle(object_matching, walkthrough.num_nodes, unshuffle.num_nodes)
    w_rows = np.flatnonzero(assignment >= 0)  # ascending: matches come out sorted by walkthrough node
    scene = _scene_similarities(walkthrough, unshuffle, w_rows, assignment[w_rows])
    matches = [
        MatchedPair(
            walkthrough_node=int(w),
            unshuffle_node=int(u),
            object_similarity=float(similarity[w, u]),
            scene_similarity=float(s),
            # float64 comparison against the exact threshold, as for matching
            moved=bool(float(s) < moved_threshold),
        )
        for w, u, s in zip(w_rows.tolist(), assignment[w_rows].tolist(), scene, strict=True)
    ]
    return _report(matches, walkthrough.num_nodes, unshuffle.num_nodes, object_match_threshold,
                   moved_threshold, EVIDENCE_SCENE_FEATURE)  # fmt: skip


def _scene_similarities(w: SceneGraph, u: SceneGraph, w_rows: np.ndarray, u_rows: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", w.node_features[w_rows], u.node_features[u_rows]).astype(np.float32)


def _report(
    matches: list[MatchedPair],
    n_w: int,
    n_u: int,
    object_match_threshold: float,
    moved_threshold: float,
    method: str,
    gone: list[int] | None = None,
    appeared: list[int] | None = None,
) -> ChangeReport:
    matches = sorted(matches, key=lambda m: m.walkthrough_node)
    matched_w = {m.walkthrough_node for m in matches}
    matched_u = {m.unshuffle_node for m in matches}
    return ChangeReport(
        matches=matches,
        unmatched_walkthrough=[i for i in range(n_w) if i not in matched_w],
        unmatched_unshuffle=[i for i in range(n_u) if i not in matched_u],
        object_match_threshold=object_match_threshold,
        moved_threshold=moved_threshold,
        method=method,
        gone=sorted(gone or []),
        appeared=sorted(appeared or []),
    )


def _without_duplicate_moves(
    matches: list[MatchedPair],
    similarity: np.ndarray,
    walkthrough: SceneGraph,
    unshuffle: SceneGraph,
    g: ChangeGeometry,
) -> list[MatchedPair]:
    """Drop a gone-appeared move that is a better one's object seen as two nodes (module docstring, 5)."""
    if g.duplicate_move_m <= 0:
        return matches
    moves = [m for m in matches if m.evidence == EVIDENCE_GONE_APPEARED]

    def rank(m: MatchedPair) -> tuple[bool, float]:
        seen = min(
            walkthrough.observation_counts[m.walkthrough_node], unshuffle.observation_counts[m.unshuffle_node]
        )
        return bool(seen >= g.pair_min_observations), m.object_similarity

    def same_move(m: MatchedPair, k: MatchedPair) -> bool:
        assert m.walkthrough_position is not None and k.walkthrough_position is not None
        assert m.unshuffle_position is not None and k.unshuffle_position is not None
        near = (
            np.linalg.norm(m.walkthrough_position - k.walkthrough_position) <= g.duplicate_move_m
            and np.linalg.norm(m.unshuffle_position - k.unshuffle_position) <= g.duplicate_move_m
        )
        alike = (
            similarity[m.walkthrough_node, k.unshuffle_node] > g.pair_threshold
            and similarity[k.walkthrough_node, m.unshuffle_node] > g.pair_threshold
        )
        return bool(near and alike)

    kept: list[MatchedPair] = []
    for m in sorted(moves, key=rank, reverse=True):
        if not any(same_move(m, k) for k in kept):
            kept.append(m)
    dropped = {id(m) for m in moves} - {id(m) for m in kept}
    return [m for m in matches if id(m) not in dropped]


def _co_observed(graph: SceneGraph) -> np.ndarray:
    """(n, n) bool: the nodes were seen in one frame (the graph's edges are every ordered pair of a frame's
    boxes), so they are two objects."""
    n = graph.num_nodes
    out = np.zeros((n, n), bool)
    if graph.num_edges:
        keys = graph.edge_keys()
        out[keys[:, 0], keys[:, 1]] = True
        out |= out.T
    return out


def _claimed(
    walkthrough: SceneGraph,
    unshuffle: SceneGraph,
    similarity: np.ndarray,
    distance: np.ndarray,
    both: np.ndarray,
    g: ChangeGeometry,
) -> np.ndarray:
    """(n_w, n_u) bool: the pair is not one object in place, because one of them belongs to a look-alike of
    the other that was seen beside it. Unshuffle node u is claimed away from walkthrough node w when a
    walkthrough node w2 seen in one frame with w (another object) looks like u (object cosine above
    in_place_threshold) and stands more than claim_margin_m nearer u than w does; the same the other way
    round. A moved object's old place is often beside a look-alike that stayed; an unshuffle map that split
    the look-alike in two would otherwise give the moved object's node a partner, or an occupier, there."""
    n_w, n_u = distance.shape
    if not math.isfinite(g.claim_margin_m) or not n_w or not n_u:
        return np.zeros((n_w, n_u), bool)
    d = np.where(both, distance, np.inf)
    alike = both & (similarity > g.in_place_threshold)
    co_w, co_u = _co_observed(walkthrough), _co_observed(unshuffle)
    # [w, w2, u]: w2 beside w, w2 like u, and w2 nearer u than w by the margin.
    by_w = (co_w[:, :, None] & alike[None, :, :] & (d[None, :, :] + g.claim_margin_m < d[:, None, :])).any(1)
    # [w, u, u2]: u2 beside u, w like u2, and w nearer u2 than u by the margin.
    by_u = (co_u[None, :, :] & alike[:, None, :] & (d[:, None, :] + g.claim_margin_m < d[:, :, None])).any(2)
    return by_w | by_u


def _geometric(
    walkthrough: SceneGraph,
    unshuffle: SceneGraph,
    similarity: np.ndarray,
    object_match_threshold: float,
    moved_threshold: float,
    object_matching: np.ndarray | None,
    g: ChangeGeometry,
) -> ChangeReport:
    wp, up = walkthrough.positions, unshuffle.positions
    wv, uv = walkthrough.position_valid, unshuffle.position_valid
    we, ue = walkthrough.extents.astype(np.float64), unshuffle.extents.astype(np.float64)
    n_w, n_u = walkthrough.num_nodes, unshuffle.num_nodes
    both = wv[:, None] & uv[None, :]
    distance = np.linalg.norm(wp[:, None, :] - up[None, :, :], axis=2)
    gate = np.maximum(g.gate_m, g.gate_extent_factor * np.minimum(we[:, None], ue[None, :]))
    in_place = both & (distance <= gate)

    # 1. in-place matching by object features plus position
    # Scene features tell instances apart better than object features here (the same object in both phases:
    # 0.8 +- 0.1, different objects 0.3 +- 0.2 on val), so a look-alike that took the place is not the object.
    scene_all = walkthrough.node_features @ unshuffle.node_features.T if n_w and n_u else np.zeros((n_w, n_u))
    claimed = _claimed(walkthrough, unshuffle, similarity, distance, both, g)
    smaller = np.minimum(we[:, None], ue[None, :])
    larger = np.maximum(we[:, None], ue[None, :])
    alike_size = (smaller <= 0) | (larger <= g.max_extent_ratio * smaller)  # an extent of 0 is not known
    same_here = in_place & (scene_all > g.in_place_scene_threshold) & ~claimed & alike_size
    if object_matching is None:
        score = np.where(both, similarity - g.distance_weight * distance, similarity)
        score = np.where(both & ~same_here, _REFUSED, score)
        assignment = np.full(n_w, -1, np.int64)
        if n_w and n_u:
            rows, cols = linear_sum_assignment(score, maximize=True)
            ok = (score[rows, cols] > _REFUSED) & (
                similarity[rows, cols].astype(np.float64) > g.in_place_threshold
            )
            assignment[rows[ok]] = cols[ok]
    else:
        assignment = _check_oracle(object_matching, n_w, n_u)
    w_rows = np.flatnonzero(assignment >= 0)
    u_rows = assignment[w_rows]
    scene = _scene_similarities(walkthrough, unshuffle, w_rows, u_rows)
    matches: list[MatchedPair] = []
    for w, u, s in zip(w_rows.tolist(), u_rows.tolist(), scene, strict=True):
        if wv[w] and uv[u]:
            d = float(distance[w, u])
            extent = max(we[w], ue[u])
            movable = extent <= g.max_movable_extent_m
            moved = movable and d > g.moved_distance_m + g.moved_extent_factor * extent
            evidence = EVIDENCE_DISPLACED
        else:
            d, moved, evidence = math.nan, bool(float(s) < moved_threshold), EVIDENCE_SCENE_FEATURE
        matches.append(MatchedPair(
            int(w), int(u), float(similarity[w, u]), float(s), bool(moved), evidence,
            wp[w].copy() if wv[w] else None, up[u].copy() if uv[u] else None, d,
        ))  # fmt: skip
    if object_matching is not None:
        return _report(matches, n_w, n_u, object_match_threshold, moved_threshold, "geometric")

    # 2. gone and appeared: unmatched, movable, seen enough, and their place seen without them
    matched_u = np.zeros(n_u, bool)
    matched_u[u_rows] = True

    def candidates(
        valid: np.ndarray, extents: np.ndarray, counts: np.ndarray, unmatched: np.ndarray
    ) -> np.ndarray:
        return np.flatnonzero(
            unmatched & valid & (extents <= g.max_movable_extent_m) & (counts >= g.min_observations)
        )

    # A place is still occupied when an object of movable size that looks like the candidate stands within the
    # candidate's own gate (a duplicate node of the same object, or it matched something else).
    own_gate_w = np.maximum(g.gate_m, g.gate_extent_factor * we)[:, None]
    own_gate_u = np.maximum(g.gate_m, g.gate_extent_factor * ue)[None, :]
    look_alike = similarity > g.occupied_threshold
    look_alike &= scene_all > g.in_place_scene_threshold  # sizes apart too: more false alarms on real frames
    u_holds = (ue <= g.max_movable_extent_m) & (unshuffle.observation_counts >= g.min_occupier_observations)
    w_holds = (we <= g.max_movable_extent_m) & (walkthrough.observation_counts >= g.min_occupier_observations)
    occupies_w = both & (distance <= own_gate_w) & look_alike & u_holds[None, :] & ~claimed
    occupies_u = both & (distance <= own_gate_u) & look_alike & w_holds[:, None] & ~claimed
    w_unmatched = assignment < 0
    w_cand = candidates(wv, we, walkthrough.observation_counts, w_unmatched)
    u_cand = candidates(uv, ue, unshuffle.observation_counts, ~matched_u)
    w_views, w_free = place_views(wp[w_cand], unshuffle.views,
                                  g.visibility_tolerance_m + g.visibility_extent_factor * we[w_cand],
                                  g.free_margin_m + g.free_extent_factor * we[w_cand])  # fmt: skip
    u_views, u_free = place_views(up[u_cand], walkthrough.views,
                                  g.visibility_tolerance_m + g.visibility_extent_factor * ue[u_cand],
                                  g.free_margin_m + g.free_extent_factor * ue[u_cand])  # fmt: skip

    def unoccupied(occupied: np.ndarray, views: np.ndarray, free: np.ndarray, clear: float) -> np.ndarray:
        if math.isinf(clear):
            return ~occupied
        return ~occupied | ((views > 0) & (free >= clear * views))

    keep_w = unoccupied(occupies_w.any(axis=1)[w_cand], w_views, w_free, g.gone_clear_fraction)
    keep_u = unoccupied(occupies_u.any(axis=0)[u_cand], u_views, u_free, g.appeared_clear_fraction)
    w_cand, w_views, w_free = w_cand[keep_w], w_views[keep_w], w_free[keep_w]
    u_cand, u_views, u_free = u_cand[keep_u], u_views[keep_u], u_free[keep_u]

    def evident(views: np.ndarray, free: np.ndarray) -> np.ndarray:
        return (views >= g.min_place_views) & (free >= g.min_free_fraction * views)

    w_ok, u_ok = evident(w_views, w_free), evident(u_views, u_free)
    if g.arrival_explains_occupied and w_cand.size and u_cand.size:
        # The place reads occupied because another object arrived there: it moved onto the place of one that
        # moved away (not the other way round: on the real sample's fragments that doubled the false alarms).
        # One that looks like the candidate may be the candidate itself, called appeared by mistake: no
        # evidence. The object features alone can miss that (the demo room: one object across the phases at
        # object cosine 0.58, scene cosine 0.95, then flagged as a swap with its look-alike neighbour).
        near = both[np.ix_(w_cand, u_cand)] & (
            distance[np.ix_(w_cand, u_cand)] <= np.minimum(own_gate_w[w_cand], own_gate_u[:, u_cand])
        )
        near &= similarity[np.ix_(w_cand, u_cand)] <= g.occupied_threshold
        near &= scene_all[np.ix_(w_cand, u_cand)] <= g.arrival_scene_threshold
        w_ok |= (w_views >= g.min_place_views) & (near & u_ok[None, :]).any(axis=1)
    gone, gone_views, gone_free = w_cand[w_ok], w_views[w_ok], w_free[w_ok]
    appeared, app_views, app_free = u_cand[u_ok], u_views[u_ok], u_free[u_ok]

    # 3. pair the gone with the appeared by object features: the well-seen first, then the rest
    paired_w, paired_u = set(), set()
    w_seen, u_seen = walkthrough.observation_counts[gone], unshuffle.observation_counts[appeared]
    for least in (g.pair_min_observations, 0) if g.pair_min_observations > 1 else (0,):
        rows_w = np.flatnonzero((w_seen >= least) & ~np.isin(gone, list(paired_w)))
        cols_u = np.flatnonzero((u_seen >= least) & ~np.isin(appeared, list(paired_u)))
        if not rows_w.size or not cols_u.size:
            continue
        sub = similarity[np.ix_(gone[rows_w], appeared[cols_u])]
        rows, cols = linear_sum_assignment(sub, maximize=True)
        for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
            if float(sub[r, c]) <= g.pair_threshold:
                continue
            i, j = int(rows_w[r]), int(cols_u[c])
            w, u = int(gone[i]), int(appeared[j])
            s = float(np.dot(walkthrough.node(w).feature, unshuffle.node(u).feature))
            matches.append(MatchedPair(
                w, u, float(sub[r, c]), s, True, EVIDENCE_GONE_APPEARED, wp[w].copy(), up[u].copy(),
                float(distance[w, u]), int(gone_views[i]), int(app_views[j]), int(gone_free[i]),
                int(app_free[j]),
            ))  # fmt: skip
            paired_w.add(w)
            paired_u.add(u)
    matches = _without_duplicate_moves(matches, similarity, walkthrough, unshuffle, g)
    return _report(
        matches, n_w, n_u, object_match_threshold, moved_threshold, "geometric",
        [int(w) for w in gone if int(w) not in paired_w],
        [int(u) for u in appeared if int(u) not in paired_u],
    )  # fmt: skip
