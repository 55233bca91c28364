"""Path stretch of a navigation map: how much longer the planned route is than the straight line.

    .venv/bin/python -m benchmarks.nav_path_stretch WORLD RUN [RUN ...]

For 400 seeded random pairs of map vertices in the same component and at least 2 m apart, the
planned path (widest, as BASS plans it, and fewest hops) is walked through the vertices' recorded
positions; its length over the straight-line distance is the stretch (1 = straight; the geodesic
around walls is longer than the straight line, so a stretch near 1.3 can already be the best
possible). Prints, per RUN: edges, components, pairs, median and 90th percentile of the stretch and
the median hops of the widest path. Used in reports/navigation/README.md.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from pipeline.replay.plan import build_adjacency, cheapest_path, components, widest_path  # noqa: E402


def stretch(world: Path, run: Path, pairs: int = 400, seed: int = 0) -> dict:
    img = pd.read_parquet(world / "images.parquet")
    edges = pd.read_parquet(run / "edges.parquet")
    ims = pd.read_parquet(run / "images.parquet").sort_values("image_id")
    names = [p.split("/")[-1] for p in ims["path"]]
    pos = img.set_index("file").loc[names, ["x_m", "y_m"]].to_numpy()
    n = len(ims)
    adj = build_adjacency(n, edges["i"].to_numpy(), edges["j"].to_numpy(), edges["weight"].to_numpy())
    label = components(adj)
    rng = np.random.default_rng(seed)
    out: dict[str, list[float]] = {"widest": [], "hops": []}
    hops = []
    for _ in range(pairs):
        a, b = (int(v) for v in rng.integers(n, size=2))
        d = float(np.linalg.norm(pos[a] - pos[b]))
        if label[a] != label[b] or d < 2.0:
            continue
        for mode in out:
            p = widest_path(adj, a, b) if mode == "widest" else cheapest_path(adj, a, b, mode)
            out[mode].append(float(np.linalg.norm(np.diff(pos[p], axis=0), axis=1).sum()) / d)
            if mode == "widest":
                hops.append(len(p) - 1)
    return {
        "run": str(run),
        "edges": len(edges),
        "components": int(label.max() + 1),
        "pairs": len(out["widest"]),
        **{f"{m}_median": float(np.median(v)) for m, v in out.items()},
        **{f"{m}_p90": float(np.percentile(v, 90)) for m, v in out.items()},
        "widest_hops_median": float(np.median(hops)),
    }


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) < 2:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    for run in args[1:]:
        print(stretch(Path(args[0]), Path(run)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
