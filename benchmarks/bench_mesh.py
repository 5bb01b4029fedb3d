"""Full mesh rebuild time: our tetrahedralization against scipy's qhull (issue 10).

A benchmark, not a test. Points are uniform random in the unit cube, rounded to float32
(as a trainer's are) and Morton-ordered (as prepare_mesh orders them); each size is
timed after a small warm-up call has loaded numba's compiled code. qhull's figure is
scipy.spatial.Delaunay alone, without build_mesh's orientation fix and tables, so it
flatters qhull.

    python benchmarks/bench_mesh.py --points 100000 1000000 [--no-qhull]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from radfoam_cl.fields.delaunay import build_mesh
from radfoam_cl.fields.tetrahedralize import tetrahedralize
from radfoam_cl.train import morton_order


def timed(function, *args):
    start = time.perf_counter()
    result = function(*args)
    return time.perf_counter() - start, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, nargs="+", default=[100_000, 1_000_000])
    parser.add_argument("--repeats", type=int, default=2, help="best of this many")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-qhull", action="store_true", help="skip scipy's qhull")
    args = parser.parse_args()

    rng = np.random.default_rng(args.seed)
    build_mesh(rng.random((1000, 3)))  # numba's cache loaded (or compiled) here
    for n in args.points:
        points = rng.random((n, 3)).astype(np.float32).astype(np.float64)
        points = points[morton_order(points)]
        tets_s = min(timed(tetrahedralize, points)[0] for _ in range(args.repeats))
        runs = [timed(build_mesh, points) for _ in range(args.repeats)]
        build_s, mesh = min(runs, key=lambda run: run[0])
        adjacency_s = timed(mesh.adjacency)[0]
        line = (
            f"{n:>9,} points  {mesh.n_tets:>10,} tets  build_mesh {build_s:7.2f} s "
            f"(tetrahedralize {tets_s:.2f} s)  adjacency {adjacency_s:.2f} s"
        )
        if not args.no_qhull:
            from scipy.spatial import Delaunay

            qhull_s = timed(Delaunay, points)[0]
            line += f"  qhull {qhull_s:.2f} s ({qhull_s / build_s:.1f}x build_mesh)"
        print(line, flush=True)


if __name__ == "__main__":
    main()
