"""van Keken et al. (1997) case 1a with jaxlip: v_rms(t) against the published first peak.

Run: ``python examples/rayleigh_taylor.py [--n 64] [--t-end 400] [--out docs/figures]``.
Writes ``rayleigh_taylor_vrms.png`` and ``rayleigh_taylor_vrms.csv`` (time, v_rms) and
prints the measured first peak. Dimensionless units (buoyancy number 1).
"""

import argparse
import pathlib
import time

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxlip.model import run  # noqa: E402
from jaxlip.scenarios.rayleigh_taylor import PEAK_TIME, PEAK_V_RMS, first_peak, rayleigh_taylor  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=64, help="elements per side (default 64)")
    parser.add_argument("--t-end", type=float, default=400.0, help="end time (default 400)")
    parser.add_argument("--out", default="docs/figures", help="output folder")
    args = parser.parse_args()
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    model, state = rayleigh_taylor(args.n, args.n)
    chunks = []
    while float(state.time) < args.t_end:
        state, series, _ = run(model, state, 20, 20)
        chunks.append(series)
        print(f"t = {float(state.time):8.2f}  step {int(state.step):5d}  v_rms {series.v_rms[-1]:.6f}", flush=True)
    series = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *chunks)
    t_peak, v_peak = first_peak(series.time, series.v_rms)
    elapsed = time.perf_counter() - start
    print(f"first peak v_rms {v_peak:.6f} at t = {t_peak:.2f} (published {PEAK_V_RMS} at {PEAK_TIME}); {elapsed:.0f} s")
    np.savetxt(out / "rayleigh_taylor_vrms.csv", np.stack([series.time, series.v_rms], axis=-1),
               delimiter=",", header="time,v_rms", comments="")
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(series.time, series.v_rms, label=f"jaxlip {args.n} x {args.n}")
    ax.plot([PEAK_TIME], [PEAK_V_RMS], "k*", ms=10, label="van Keken et al. 1997, first peak")
    ax.set_xlabel("time (dimensionless)")
    ax.set_ylabel("v_rms")
    ax.set_title(f"Rayleigh-Taylor case 1a: peak {v_peak:.6f} at t = {t_peak:.1f}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "rayleigh_taylor_vrms.png", dpi=110)
    print(f"wrote {out / 'rayleigh_taylor_vrms.png'}")


if __name__ == "__main__":
    main()
