"""What bench/torch_plan.py and bench/jax_plan.py share: their command line (the one
`hint-bench plan` calls them with) and the JSON they print."""
import argparse
import json
import statistics


def parse_args(doc):
    ap = argparse.ArgumentParser(description=doc)
    ap.add_argument("--perception", required=True)
    ap.add_argument("--dynamics", required=True)
    ap.add_argument("--image", required=True)
    ap.add_argument("--state", default="")
    ap.add_argument("--samples", type=int, default=4096)
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--seed", type=int, default=1)
    return ap.parse_args()


def report(times, first, **extra):
    """Prints median and p99 of the timed plans (ms) and the first plan's first action."""
    times = sorted(times)
    print(json.dumps({
        "median_ms": statistics.median(times),
        "p99_ms": times[min(len(times) - 1, round((len(times) - 1) * 0.99))],
        "first_action": first,
        **extra,
    }))
