"""`eval_representation`: triplet retrieval, linear probes and object matching of encoders on held-out rooms.

- Retrieval (paper Sec. 5.1; CSR 84.3 vs 52.4 for random features): a triplet is correct when the query pair's
  embedding is closer (cosine) to the same pair seen from another pose than to that view after one object of
  the pair was moved.
- Linear probes (CSR 85.3 vs 51.8 mean accuracy): a multinomial logistic regression on the features before the
  head, trained on the probe set's train split and scored on its test split, for [support] (3 classes) and
  [sibling] (2 classes); the mean over the two tasks is reported.

- Object matching (no paper number): each view of an instance in state 0 (the walkthrough, or configuration
  0) must be nearest to a view of the same instance in state 1 among the views of that room's instances seen
  in both states, the object encoder's job in change detection. The scene encoder (its node embedding) is
  scored too, as the check that the object encoder is worth its own weights.

The same numbers for a random-init encoder of the same architecture are the baseline.

    eval_representation --checkpoint runs/scene/encoder.pt --retrieval data/val_retrieval.npz \
                        --probes data/val_probes.npz [--object-checkpoint runs/object/encoder.pt \
                        --objects data/val_objects.npz] [--json results.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 - the usual torch alias

from csr_ros.datasets.object_matching import ObjectMatchingSet
from csr_ros.datasets.probes import ProbeSet
from csr_ros.datasets.retrieval import RetrievalSet
from csr_ros.model.checkpoint import load_checkpoint
from csr_ros.model.encoder import CSREncoder, EncoderConfig, build_encoder, get_config, make_input
from csr_ros.sim.episode import SAME_RECEPTACLE_MIN_DISTANCE

PROBE_TASKS = ("support", "sibling")
# Bins of the moved object's box shift between the positive and negative views (px of the source image).
SHIFT_BINS_PX = (0.0, 20.0, 40.0, 80.0, float("inf"))


class DecodedFrames:
    """The images of a list of stored frames, each decoded once however often it is listed: `embed` slices
    it like the (n, H, W, 3) array it stands for (a set lists a frame once per sample that uses it)."""

    def __init__(self, images: np.ndarray, index: np.ndarray) -> None:
        self.images, self.index = images, index

    @classmethod
    def of(cls, decode: Callable[[np.ndarray], np.ndarray], *frame_lists: np.ndarray) -> list[DecodedFrames]:
        """One DecodedFrames per list, all sharing one decode of the frames any of them lists."""
        unique, inverse = np.unique(np.concatenate(frame_lists), return_inverse=True)
        images = decode(unique) if unique.size else np.zeros((0, 1, 1, 3), np.uint8)  # decode needs a frame
        bounds = np.cumsum([0] + [len(f) for f in frame_lists])
        return [cls(images, inverse[a:b]) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, rows: slice) -> np.ndarray:
        return self.images[self.index[rows]]


@torch.no_grad()
def embed(
    model: CSREncoder,
    config: EncoderConfig,
    images: np.ndarray | DecodedFrames,
    boxes_i: np.ndarray,
    boxes_j: np.ndarray,
    features: bool = False,
    batch: int = 64,
) -> np.ndarray:
    """Embeddings (L2-normalised) or pre-head features of pairs, one row per (image, box i, box j)."""
    model.eval()
    out = []
    for start in range(0, len(images), batch):
        x = make_input(
            images[start : start + batch],
            boxes_i[start : start + batch],
            boxes_j[start : start + batch],
            config.image_size,
            config.pair_window,
        )
        out.append((model.features(x) if features else model(x)).float().numpy())
    width = config.feature_dim if features else config.embedding_dim
    return np.concatenate(out) if out else np.zeros((0, width), np.float32)


def retrieval_accuracy(model: CSREncoder, config: EncoderConfig, data: RetrievalSet) -> dict[str, Any]:
    """Fraction of triplets whose positive is closer to the query than the negative (nodes, edges, all)."""
    names = ("query", "positive", "negative")
    images = DecodedFrames.of(data.decode, *(getattr(data, f"{role}_frame") for role in names))
    roles = {}
    for role, frames in zip(names, images, strict=True):
        boxes = getattr(data, f"{role}_boxes")
        roles[role] = embed(model, config, frames, boxes[:, 0], boxes[:, 1])
    correct = (roles["query"] * roles["positive"]).sum(1) > (roles["query"] * roles["negative"]).sum(1)
    return retrieval_scores(correct, data)


def retrieval_scores(correct: np.ndarray, data: RetrievalSet) -> dict[str, Any]:
    """Accuracy of per-triplet outcomes, over all, nodes, edges, moves of at least 0.3 m (the minimum of a
    move on the same receptacle, and in practice of every episode's move: 133 moved objects of the 40 test
    episodes moved 0.30 m or more), and by how far the moved box shifted (the last bin has max_px None)."""

    def mean(m: np.ndarray) -> float:
        return float(correct[m].mean()) if m.any() else float("nan")

    shift = data.moved_box_shift
    bins = []
    for lo, hi in zip(SHIFT_BINS_PX[:-1], SHIFT_BINS_PX[1:], strict=True):
        m = (shift >= lo) & (shift < hi)
        top = hi if np.isfinite(hi) else None  # JSON has no infinity
        bins.append({"min_px": lo, "max_px": top, "triplets": int(m.sum()), "accuracy": mean(m)})
    far = data.moved_distance >= SAME_RECEPTACLE_MIN_DISTANCE
    return {
        "accuracy": mean(np.ones(len(correct), bool)),
        "node_accuracy": mean(data.is_node),
        "edge_accuracy": mean(~data.is_node),
        "triplets": int(len(correct)),
        "episode_move_accuracy": mean(far),
        "episode_move_triplets": int(far.sum()),
        "by_box_shift": bins,
    }


def object_matching_accuracy(
    model: CSREncoder, config: EncoderConfig, data: ObjectMatchingSet
) -> dict[str, float]:
    """Fraction of state-0 views whose nearest state-1 view of the same room (cosine of the (i, i) embeddings,
    as the object features are made) shows the same instance: all, objects, receptacles, moved objects."""
    (images,) = DecodedFrames.of(data.decode, data.frame)
    return object_matching_scores(embed(model, config, images, data.box, data.box), data)


def object_matching_scores(emb: np.ndarray, data: ObjectMatchingSet) -> dict[str, float]:
    """`object_matching_accuracy` from given unit embeddings (n, L), one per view of `data`. Across
    configurations every object moved, so moved_accuracy equals object_accuracy there."""
    if emb.shape[0] != len(data):
        raise ValueError(f"{emb.shape[0]} embeddings for {len(data)} views")
    correct = np.zeros(len(data), bool)
    query = data.configuration == 0
    candidates = []
    for room in np.unique(data.room):
        q = np.flatnonzero((data.room == room) & query)
        g = np.flatnonzero((data.room == room) & ~query)
        if not q.size or not g.size:
            continue
        nearest = g[np.argmax(emb[q] @ emb[g].T, axis=1)]
        correct[q] = data.instance[nearest] == data.instance[q]
        candidates.append((q.size, np.unique(data.instance[g]).size))
    pick = data.pickupable

    def mean(m: np.ndarray) -> float:
        return float(correct[m].mean()) if m.any() else float("nan")

    return {
        "accuracy": mean(query),
        "object_accuracy": mean(query & pick),
        "receptacle_accuracy": mean(query & ~pick),
        "moved_accuracy": mean(query & data.moved),
        # A uniform guess among the room's instances, weighted like the accuracy: per query.
        "chance": float(np.average([1.0 / c for _, c in candidates], weights=[q for q, _ in candidates]))
        if candidates
        else float("nan"),
        "queries": int(query.sum()),
    }


def fit_logistic_regression(
    x: np.ndarray, y: np.ndarray, classes: int, weight_decay: float = 1e-3, steps: int = 200
) -> tuple[torch.Tensor, torch.Tensor, np.ndarray, np.ndarray]:
    """Multinomial logistic regression on standardised features (L-BFGS); returns weights and the scaler."""
    mean, std = x.mean(0), x.std(0) + 1e-6
    xt = torch.from_numpy((x - mean) / std).float()
    yt = torch.from_numpy(y).long()
    w = torch.zeros(x.shape[1], classes, requires_grad=True)
    b = torch.zeros(classes, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], lr=1.0, max_iter=steps, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = F.cross_entropy(xt @ w + b, yt) + weight_decay * (w * w).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return w.detach(), b.detach(), mean, std


def probe_accuracy(model: CSREncoder, config: EncoderConfig, data: ProbeSet) -> dict[str, float]:
    """Test accuracy of a linear probe per task and their mean."""
    result: dict[str, float] = {}
    for task in PROBE_TASKS:
        train, test = data.samples(task, "train"), data.samples(task, "test")
        if not len(train) or not len(test):
            result[task] = float("nan")
            continue
        train_images, test_images = DecodedFrames.of(data.decode, train.frames, test.frames)
        f_train = embed(model, config, train_images, train.box_i, train.box_j, features=True)
        f_test = embed(model, config, test_images, test.box_i, test.box_j, features=True)
        w, b, mean, std = fit_logistic_regression(f_train, train.labels, data.num_classes(task))
        predicted = (torch.from_numpy((f_test - mean) / std).float() @ w + b).argmax(1).numpy()
        result[task] = float((predicted == test.labels).mean())
    result["mean"] = float(np.mean([result[t] for t in PROBE_TASKS]))
    return result


def evaluate(
    model: CSREncoder,
    config: EncoderConfig,
    retrieval: RetrievalSet | None,
    probes: ProbeSet | None,
    objects: ObjectMatchingSet | None = None,
) -> dict[str, Any]:
    """The metrics of the sets given (None: skipped)."""
    out: dict[str, Any] = {}
    if retrieval is not None:
        out["retrieval"] = retrieval_accuracy(model, config, retrieval)
    if probes is not None:
        out["probes"] = probe_accuracy(model, config, probes)
    if objects is not None:
        out["object_matching"] = object_matching_accuracy(model, config, objects)
    return out


def _row(name: str, r: dict[str, Any]) -> str:
    ret = r.get("retrieval", {})
    pr = r.get("probes", {})

    def pct(v: float | None) -> str:
        return "   -  " if v is None or not np.isfinite(v) else f"{100 * v:6.1f}"

    retrieval = " ".join(pct(ret.get(k)) for k in ("accuracy", "node_accuracy", "edge_accuracy"))
    probes = " ".join(pct(pr.get(k)) for k in ("support", "sibling", "mean"))
    om = r.get("object_matching", {})
    objects = " ".join(pct(om.get(k)) for k in ("accuracy", "object_accuracy", "moved_accuracy"))
    return f"{name:28s} {retrieval}   {probes}   {objects}"


def _shift_table(retrieval: dict[str, dict[str, Any]]) -> str:
    """Retrieval by how far the moved box shifted, and over moves an episode could make."""
    first = next(iter(retrieval.values()))
    heads = [
        f"{b['min_px']:.0f}-{b['max_px']:.0f} px" if b["max_px"] is not None else f">= {b['min_px']:.0f} px"
        for b in first["by_box_shift"]
    ]
    far = f">= {SAME_RECEPTACLE_MIN_DISTANCE} m"
    lines = [
        "retrieval % by the moved box's shift (positive vs negative view), and over moves of "
        f">= {SAME_RECEPTACLE_MIN_DISTANCE} m (an episode's smallest):",
        f"{'encoder':28s} " + " ".join(f"{h:>10s}" for h in heads) + f" {far:>10s}",
        f"{'triplets':28s} "
        + " ".join(f"{b['triplets']:>10d}" for b in first["by_box_shift"])
        + f" {first['episode_move_triplets']:>10d}",
    ]
    for name, r in retrieval.items():
        cells = [b["accuracy"] for b in r["by_box_shift"]] + [r["episode_move_accuracy"]]
        lines.append(
            f"{name:28s} "
            + " ".join(f"{'-':>10s}" if not np.isfinite(v) else f"{100 * v:10.1f}" for v in cells)
        )
    return "\n".join(lines)


def evaluate_checkpoints(
    checkpoint: Path | None,
    object_checkpoint: Path | None,
    retrieval_path: Path | None,
    probes_path: Path | None,
    objects_path: Path | None,
    config: str | None = None,
    seed: int = 0,
) -> tuple[dict[str, dict[str, Any]], tuple[Any, Any, Any]]:
    """Score the checkpoints and a random-init encoder (of `config`, default the first checkpoint's) on the
    held-out sets given; returns (results per encoder, the loaded sets). The object checkpoint is scored on
    the object-matching views only. Raises FileNotFoundError, CheckpointError, DatasetError, KeyError, or
    ValueError when nothing is given to score."""
    if retrieval_path is None and probes_path is None and objects_path is None:
        raise ValueError("give --retrieval, --probes and/or --objects")
    if object_checkpoint is not None and objects_path is None:
        raise ValueError("--object-checkpoint is scored on --objects; give that set too")
    retrieval = RetrievalSet.load(retrieval_path) if retrieval_path else None
    probes = ProbeSet.load(probes_path) if probes_path else None
    objects = ObjectMatchingSet.load(objects_path) if objects_path else None
    # (name, model, config, scored on the retrieval and probe sets too)
    models: list[tuple[str, CSREncoder, EncoderConfig, bool]] = []
    for path, scene in ((checkpoint, True), (object_checkpoint, False)):
        if path is not None:
            model, model_config, _ = load_checkpoint(path)
            name = f"CSR{'' if scene else ' object'} ({path.parent.name or path.name})"
            models.append((name, model, model_config, scene))
    base_config = get_config(config) if config else (models[0][2] if models else None)
    if base_config is None:
        raise ValueError("give --checkpoint, --object-checkpoint and/or --config")
    torch.manual_seed(seed)
    models.append((f"random init ({base_config.name})", build_encoder(base_config), base_config, True))
    results = {}
    for name, model, model_config, scene in models:
        if scene:
            results[name] = evaluate(model, model_config, retrieval, probes, objects)
        else:
            results[name] = evaluate(model, model_config, None, None, objects)
    return results, (retrieval, probes, objects)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="eval_representation", description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=None, help="scene encoder checkpoint to evaluate")
    parser.add_argument(
        "--object-checkpoint",
        type=Path,
        default=None,
        help="object encoder checkpoint, scored on --objects only (the scene encoder is scored there too)",
    )
    parser.add_argument(
        "--config",
        default=None,
        help="encoder config of the random-init baseline (default: the checkpoint's)",
    )
    parser.add_argument(
        "--retrieval", type=Path, default=None, help="retrieval triplets (build_retrieval_set)"
    )
    parser.add_argument("--probes", type=Path, default=None, help="probe sets (build_probe_set)")
    parser.add_argument("--objects", type=Path, default=None, help="object-matching views (build_object_set)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random-init baseline")
    parser.add_argument("--json", type=Path, default=None, help="also write the results as JSON")
    args = parser.parse_args(argv)
    if args.retrieval is None and args.probes is None and args.objects is None:
        parser.error("give --retrieval, --probes and/or --objects")
    if args.object_checkpoint is not None and args.objects is None:
        parser.error("--object-checkpoint is scored on --objects; give that set too")
    if args.checkpoint is None and args.object_checkpoint is None and args.config is None:
        parser.error("give --checkpoint, --object-checkpoint and/or --config")
    try:
        results, sets = evaluate_checkpoints(
            args.checkpoint, args.object_checkpoint, args.retrieval, args.probes, args.objects,
            args.config, args.seed,
        )  # fmt: skip
    except (ValueError, FileNotFoundError, KeyError) as exc:  # CheckpointError, DatasetError: ValueErrors
        print(f"[eval_representation] error: {exc}", file=sys.stderr)
        return 1
    retrieval, probes, objects = sets
    print(f"{'encoder':28s} {'retrieval %':>20s}   {'linear probe %':>20s}   {'object matching %':>20s}")
    print(
        f"{'':28s} {'all':>6s} {'nodes':>6s} {'edges':>6s}   {'supp.':>6s} {'sibl.':>6s} {'mean':>6s}   "
        f"{'all':>6s} {'objs.':>6s} {'moved':>6s}"
    )
    for name, r in results.items():
        print(_row(name, r))
    counts = []
    if retrieval is not None:
        counts.append(f"{len(retrieval)} triplets")
    if probes is not None:
        counts.append(f"{len(probes)} probe samples")
    if objects is not None:
        chance = next(iter(results.values()))["object_matching"]["chance"]
        queries = int((objects.configuration == 0).sum())
        counts.append(f"{queries} object queries (chance {100 * chance:.1f} %)")
    print(f"held-out: {', '.join(counts)}; paper (AI2-THOR): retrieval 84.3 vs 52.4, probes 85.3 vs 51.8")
    if retrieval is not None:
        print(_shift_table({n: r["retrieval"] for n, r in results.items() if "retrieval" in r}))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
