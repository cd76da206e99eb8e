# Paired success difference of two `hint-bench navigate --json` outputs, cell by cell:
#   python3 docs/results/pair.py DIR/A.json DIR/B.json
# B minus A, per episode (world, start, trial), with a normal 95 % interval.
import json, math, os, sys
a_path, b_path = sys.argv[1], sys.argv[2]
a_name = os.path.basename(a_path).removesuffix('.json'); b_name = os.path.basename(b_path).removesuffix('.json')
A = json.load(open(a_path)); B = json.load(open(b_path))
for ca, cb in zip(A['cells'], B['cells']):
    assert ca['env'] == cb['env']
    ra = {(r['world'], r['start'], r['trial']): r['success'] for r in ca['runs']}
    rb = {(r['world'], r['start'], r['trial']): r['success'] for r in cb['runs']}
    keys = sorted(set(ra) & set(rb)); n = len(keys)
    d = [int(rb[k]) - int(ra[k]) for k in keys]
    mean = sum(d) / n; sd = math.sqrt(sum((x - mean) ** 2 for x in d) / (n - 1)) if n > 1 else 0
    half = 1.96 * sd / math.sqrt(n)
    won = sum(1 for x in d if x > 0); lost = sum(1 for x in d if x < 0)
    print(f"{ca['env']:10s} {a_name}: {ca['successes']}/{ca['episodes']} coll {ca['collisions']}  {b_name}: {cb['successes']}/{cb['episodes']} coll {cb['collisions']}  diff {100*mean:+.1f} pts (95% +-{100*half:.1f}), won {won} lost {lost}")
