"""The corridor data (two traversals of one corridor) -> a dataset directory.

Input (e.g. ``../shared/data/corridor``)::

    SRC/ref/0000000.jpg ...       reference traversal: the map, one GT node per frame
    SRC/query/0000000.jpg ...     query traversal: the stream, in file order
    SRC/ground_truth_new.npy      object array, row = [query_index, [valid reference indices]]

The data has no metric poses: reference frame ``k`` is placed at ``x_m = k`` (one "metre" per
frame along the corridor, an ordering, not a measurement), GT edges join consecutive
reference frames, and ``valid_nodes.json`` keeps each query's full set of valid references: a
frame counts as correct when its estimate is any of them. ``node_id`` of query ``q`` is reference
``q`` when that one is valid (the two traversals are aligned frame by frame and each valid set
is a window around it), else the middle of its valid set. The reference traversal itself, in
file order, is the map-view stream ``view`` (frame k = reference k, scored against k exactly;
:func:`~.folder_csv.write_view_stream`).

    python -m pipeline.replay.sources.corridor SRC OUT
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from pipeline.artifacts import DatasetLayout
from pipeline.errors import UserError
from pipeline.replay.sources import run_cli
from pipeline.replay.sources.folder_csv import write_dataset

__all__ = ["convert", "main", "read_ground_truth"]

_EXT = (".jpg", ".jpeg", ".png")


def read_ground_truth(path: Path, n_queries: int) -> list[list[int]]:
    """Valid reference indices per query [n_queries lists] from ``ground_truth_new.npy``."""
    path = Path(path)
    if not path.is_file():
        raise UserError(path, "ground-truth file not found")
    try:
        gt = np.load(path, allow_pickle=True)  # an object array of Python lists (the published format)
    except (OSError, ValueError) as exc:
        raise UserError(path, f"not a readable .npy file ({exc})") from None
    valid: list[list[int] | None] = [None] * n_queries
    for row in gt:
        q, refs = int(row[0]), [int(r) for r in np.atleast_1d(row[1])]
        if 0 <= q < n_queries:
            valid[q] = refs
    missing = [k for k, v in enumerate(valid) if not v]
    if missing:
        raise UserError(path, f"{len(missing)} queries have no valid references (first: {missing[0]})")
    return [v for v in valid if v is not None]


def convert(src: Path, out: Path, link: bool = True) -> DatasetLayout:
    """Write the dataset directory ``out`` from the corridor folder ``src``."""
    src = Path(src)
    for sub in ("ref", "query"):
        if not (src / sub).is_dir():
            raise UserError(src, f"no {sub}/ folder")
    refs = sorted(p for p in (src / "ref").iterdir() if p.suffix.lower() in _EXT)
    queries = sorted(p for p in (src / "query").iterdir() if p.suffix.lower() in _EXT)
    if not refs or not queries:
        raise UserError(src, "ref/ and query/ must hold frames")
    valid = read_ground_truth(src / "ground_truth_new.npy", len(queries))
    if max(max(v) for v in valid) >= len(refs):
        raise UserError(src / "ground_truth_new.npy", "a valid reference index exceeds the reference frames")
    n = len(refs)
    xy = np.stack([np.arange(n, dtype=np.float64), np.zeros(n)], 1)
    edges = np.stack([np.arange(n - 1), np.arange(1, n)], 1)
    node = np.array([q if q in v else v[len(v) // 2] for q, v in enumerate(valid)])
    return write_dataset(
        out,
        refs,
        [p.name for p in refs],
        xy,
        [None] * n,
        edges,
        queries,
        [p.name for p in queries],
        None,
        [None] * len(queries),
        node,
        np.arange(len(queries), dtype=np.float64).tolist(),
        valid=valid,
        link=link,
        source=f"corridor {src}",
        view_t=np.arange(n, dtype=np.float64).tolist(),
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m pipeline.replay.sources.corridor", description=__doc__.splitlines()[0])
    p.add_argument("src", type=Path, help="corridor folder (ref/, query/, ground_truth_new.npy)")
    p.add_argument("out", type=Path, help="dataset directory to write")
    p.add_argument("--copy", action="store_true", help="copy images instead of hard-linking")
    args = p.parse_args(argv)
    return run_cli(lambda: print(convert(args.src, args.out, not args.copy).root))


if __name__ == "__main__":
    raise SystemExit(main())
