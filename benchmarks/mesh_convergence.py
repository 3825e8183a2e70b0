"""Mesh convergence of the default seed run: the closing figures at several meshes.

    python benchmarks/mesh_convergence.py [--meshes 36x24 72x48 144x96] [--out runs/mesh-convergence]

Each mesh runs the default scenario (every model.md default but the mesh) to rest or
``t_end`` in a fresh process and records its closing figures (contact time, peak and
final force on the obstacle, ``Dx(P)``, ``J(P')``, run-out, time to rest), its wall time and
whether it completed. Writes ``benchmarks/results/mesh_convergence.json``, rewritten after
each mesh, with the relative differences between the two finest meshes that completed.
The finest mesh may run for an hour or more on the 2-core machine.
"""

import argparse
import json
import sys
import time

from _common import RESULTS, in_fresh_process, machine, write

FIGURES = (
    "contact_time_s", "peak_force_N_per_m", "final_force_N_per_m", "final_dx_P_m", "final_j_Pprime_Pa",
    "run_out_m", "time_to_rest_s",
)


def _worker(mesh: str, out: str) -> dict:
    import jaxlip  # noqa: F401  (float64)
    from jaxlip.mudflow import MudflowParameters, RunError, run_mudflow

    nx, ny = (int(n) for n in mesh.split("x"))
    start = time.perf_counter()
    try:
        summary = run_mudflow(MudflowParameters(nx=nx, ny=ny), f"{out}/{mesh}", figures=False, progress=False)
        stopped = None
    except RunError as error:
        summary, stopped = error.summary, str(error)
    closing = summary["closing"] if summary else {}
    return {"mesh": mesh, "completed": stopped is None, "stopped": stopped, "wall_s": time.perf_counter() - start,
            **{k: closing.get(k) for k in (*FIGURES, "ended", "steps", "soil_mass_change", "soil_area_change")}}


def _differences(rows: list[dict]) -> dict | None:
    done = [r for r in rows if r["completed"]]
    if len(done) < 2:
        return None
    coarse, fine = done[-2], done[-1]
    return {
        "meshes": [coarse["mesh"], fine["mesh"]],
        **{k: None if None in (coarse[k], fine[k]) or fine[k] == 0 else coarse[k] / fine[k] - 1.0 for k in FIGURES},
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", nargs="+", default=["36x24", "72x48", "144x96"])
    parser.add_argument("--out", default="runs/mesh-convergence")
    parser.add_argument("--worker", metavar="MESH", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(_worker(args.worker, args.out)))
        return 0
    rows, record = [], {"machine": machine()}
    for mesh in args.meshes:
        rows.append(in_fresh_process(__file__, "--worker", mesh, "--out", args.out))
        print(json.dumps(rows[-1]), flush=True)
        record |= {"meshes": rows, "finest_two_relative_difference": _differences(rows)}
        write("mesh_convergence", record)
    print(f"wrote {RESULTS / 'mesh_convergence.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
