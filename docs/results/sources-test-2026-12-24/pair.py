# The data-source table's comparisons on the 75 test episodes per cell (first25 + replication50),
# paired by episode, with a normal 95 % interval of the mean difference:
#   python3 docs/results/sources-test-2026-12-24/pair.py [DIR]
# DIR: a run's folder holding first25/ and replication50/ (default: this script's own).
import json, math, os, sys

here = sys.argv[1] if len(sys.argv) > 1 else os.path.dirname(os.path.abspath(__file__))
runs = {}  # (model, env) -> success per episode, both runs in order
for part in ("first25", "replication50"):
    for c in json.load(open(os.path.join(here, part, "paper.json")))["cells"]:
        runs.setdefault((c["row"], c["env"]), []).extend(bool(r["success"]) for r in c["runs"])

for env, a, b in [("urban", "jackal", "kobuki+jackal"),
                  ("industrial", "person", "kobuki+jackal+person"),
                  ("industrial", "kobuki+jackal", "kobuki+jackal+person"),
                  ("industrial", "jackal", "kobuki+jackal")]:
    x, y = runs[(a, env)], runs[(b, env)]
    d = [int(q) - int(p) for p, q in zip(x, y)]
    n = len(d); m = sum(d) / n
    sd = math.sqrt(sum((v - m) ** 2 for v in d) / (n - 1))
    print(f"{env:10s} {a} {sum(x)}/{n} -> {b} {sum(y)}/{n}: {100 * m:+.1f} ± {196 * sd / math.sqrt(n):.1f} pts,"
          f" won {sum(v > 0 for v in d)} lost {sum(v < 0 for v in d)}")
