#!/bin/bash
# Issue 18's fit comparison, in one run: `piezo-workbench fit` and scipy's differential
# evolution with a numba cost (benches/scipy_de_reference.py), seeds 1-5, both with the
# starting state h0 searched (issue 29; both sides' default), on the same
# 40 000-sample sweep of the discrete model (0-130 V, two periods at 0.5 Hz, 10 kHz,
# sigma = 0.01 um). Needs `pip install scipy numba`. Usage:
#   cargo build --release && bash benches/fit_vs_scipy.sh [WORKDIR]
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
bin="$here/target/release/piezo-workbench"
work=${1:-$(mktemp -d)}
mkdir -p "$work" && cd "$work"
python3 -c "
import math
with open('input.csv', 'w') as f:
    f.write('t_s,u_v\n')
    for i in range(40000):
        f.write(f'{i/1e4:.6f},{65.0*(1-math.cos(2*math.pi*0.5*i/1e4)):.12f}\n')
"
"$bin" synth --params k=0.36,alpha=0.06,beta=0.008,gamma=0.004 --input input.csv \
    --noise-um 0.01 --seed 1 --out sweep.csv >/dev/null
for s in 1 2 3 4 5; do "$bin" fit sweep.csv --seed $s --json > "ours-$s.json"; done
python3 "$here/benches/scipy_de_reference.py" sweep.csv --sigma-um 0.01 --seeds 1 2 3 4 5 > scipy.json
python3 "$here/benches/scipy_de_reference.py" sweep.csv --sigma-um 0.01 --seeds 1 2 3 4 5 \
    --parallel > scipy-parallel.json
python3 - <<'PY'
import json
ours = [json.load(open(f"ours-{s}.json")) for s in range(1, 6)]
sp = json.load(open("scipy.json"))
spp = json.load(open("scipy-parallel.json"))
walls = sorted(o["wall_s"] for o in ours)
reached = sum(o["rmse_um"] < 1.05 * 0.01 for o in ours)
for o, r in zip(ours, sp["scipy_de_numba"]):
    print(f"seed {o['seed']}: ours {o['wall_s']*1e3:7.1f} ms J/σ {o['rmse_um']/0.01:.4f} "
          f"({o['evaluations']} passes) | scipy {r['wall_s']*1e3:7.1f} ms J/σ {r['rmse_um']/0.01:.4f} "
          f"({r['evaluations']} evaluations, reached {r['reached']})")
print(json.dumps({
    "ours_median_wall_s": walls[2], "ours_reached": reached,
    "scipy_median_wall_s": sp["median_wall_s"], "scipy_reached": sp["reached"],
    "scipy_parallel_median_wall_s": spp["median_wall_s"], "scipy_parallel_reached": spp["reached"],
    "speedup": sp["median_wall_s"] / walls[2],
    "speedup_over_parallel": spp["median_wall_s"] / walls[2],
}))
PY
