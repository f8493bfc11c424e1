"""bench_link on the shipped bag: message sizes that grow with the boxes as the local graph's features do."""

from __future__ import annotations

import json
from pathlib import Path

from csr_ros.eval.bench_link import main


def test_sizes_per_box_count(tmp_path: Path) -> None:
    out = tmp_path / "link.json"
    assert main(["--boxes", "2,4", "--frames", "1", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    two, four = result["per_boxes"]["2"], result["per_boxes"]["4"]
    # n boxes: n node and n object features, n(n-1) edge features, float32; they are most of the message
    for n, r in ((2, two), (4, four)):
        assert r["local_graph_feature_bytes"] == 4 * (n * n * r["feature_dim"] + n * r["object_feature_dim"])
    assert four["/csr/local_graph"] > four["local_graph_feature_bytes"] > 0.9 * four["/csr/local_graph"]
    assert four["/csr/detections"] > two["/csr/detections"]
    assert result["fps"] > 0 and result["bag_topics"]["/camera/image_raw/compressed"] > 1000
