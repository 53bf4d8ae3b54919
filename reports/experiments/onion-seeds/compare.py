"""Three seeds of the onion report's checked folds on one kind of CPU, beside three kinds.

python3 compare.py   (from anywhere; reads ./seed-100 and ./seed-200, seed 0 from
../onion-cpu-kind-3, and for the spread between kinds ../../onion_sorting and ../onion-cpu-kind)
"""

import json
import pathlib
import statistics

HERE = pathlib.Path(__file__).resolve().parent
REPORTS = HERE.parents[1]
SEEDS = {
    "seed 0": REPORTS / "experiments/onion-cpu-kind-3",
    "seed 100": HERE / "seed-100",
    "seed 200": HERE / "seed-200",
}
KINDS = {
    "family 26 model 2": REPORTS / "experiments/onion-cpu-kind-3",
    "family 25 model 1": REPORTS / "onion_sorting",
    "family 25 model 17": REPORTS / "experiments/onion-cpu-kind",
}
HEADS = ["onion_loc", "eef_loc", "status", "action"]


def load(dirs):
    return {name: json.loads((d / "report.json").read_text()) for name, d in dirs.items()}


def checks(report):
    return {(a["what"], a["head"]): a for a in report["acceptance"]}


def fails(value, limit, what):
    # A margin over a baseline must be positive; a drop must stay within its limit.
    return value <= limit if what.startswith("MVSA-Net - ") else value > limit


def fmt(xs):
    return " / ".join(f"{x:.2f}" for x in xs)


seeds = load(SEEDS)
kinds = load(KINDS)
seed_checks = {name: checks(r) for name, r in seeds.items()}
kind_checks = {name: checks(r) for name, r in kinds.items()}
order = list(seed_checks["seed 0"])

print("checks passed of 76, each sample alone")
for name, r in list(seeds.items()) + list(kinds.items())[1:]:
    acc = r["acceptance"]
    print(f"  {name:<20} {sum(a['pass'] for a in acc)} of {len(acc)}")
print()

print("every check: seed 0, 100, 200, their mean (value; limit); * marks a failure")
mean_failing = 0
seed_spread, kind_spread = [], []
for key in order:
    a = seed_checks["seed 0"][key]
    values = [seed_checks[s][key]["value"] for s in seeds]
    cells = [f"{v:+7.2f}{' ' if seed_checks[s][key]['pass'] else '*'}" for s, v in zip(seeds, values)]
    mean = sum(values) / len(values)
    bad = fails(mean, a["limit"], a["what"])
    mean_failing += bad
    cells.append(f"{mean:+7.2f}{'*' if bad else ' '}")
    seed_spread.append(max(values) - min(values))
    kv = [kind_checks[k][key]["value"] for k in kinds if key in kind_checks[k]]
    kind_spread.append(max(kv) - min(kv))
    print(f"  {a['what']:<48} {a['head']:<10} {'  '.join(cells)}  limit {a['limit']:g}")
print(f"  mean of the three seeds: {len(order) - mean_failing} of {len(order)} checks pass")
print()

# The three seeds here and the two other kinds' seed-0 samples: five trainings of each fold.
five = [seed_checks[s] for s in seeds] + [kind_checks[k] for k in list(kinds)[1:]]
five_failing = []
for key in order:
    a = seed_checks["seed 0"][key]
    mean = statistics.mean(c[key]["value"] for c in five)
    if fails(mean, a["limit"], a["what"]):
        five_failing.append(f"{a['what']} {a['head']} {mean:+.2f}")
print(f"mean of all five samples (three seeds here, model 1, model 17): "
      f"{len(order) - len(five_failing)} of {len(order)} checks pass {five_failing}")
for cond in ("top:overexpose", "top:strong_noise", "front:overexpose"):
    for head in HEADS:
        key = (f"drop with {cond}", head)
        vals = [c[key]["value"] for c in five]
        if max(vals) > 3:
            print(f"  {cond} {head}: {fmt(vals)} (mean {statistics.mean(vals):.2f})")
print()

print("spread of a check's value (max - min, points): between the three seeds, between the three kinds")
for label, xs in (("seeds", seed_spread), ("kinds", kind_spread)):
    print(f"  {label}: median {statistics.median(xs):.2f}, mean {statistics.mean(xs):.2f}, max {max(xs):.2f}")
robust = [i for i, key in enumerate(order) if not key[0].startswith("MVSA-Net - ")]
for label, xs in (("seeds", seed_spread), ("kinds", kind_spread)):
    r = [xs[i] for i in robust]
    print(f"  {label}, robustness drops only: median {statistics.median(r):.2f}, max {max(r):.2f}")
print()

print("MVSA-Net clean (onion_loc / eef_loc / status / action)")
for name, r in seeds.items():
    row = next(x for x in r["rows"] if x["name"] == "MVSA-Net")
    print(f"  {name:<20} {fmt(row['mean'])}")
print()

def score(scores, head):
    return scores["action"] if head == 3 else scores["state"][head]


WATCH = [("front:overexpose", 3), ("top:overexpose", 2), ("top:strong_noise", 2), ("top:dead", 2)]
print("per fold drop in points against the fold's clean score (MVSA-Net)")
for cond, head in WATCH:
    print(f"  {cond}, {HEADS[head]}")
    for name, d in SEEDS.items():
        drops = []
        for k in range(5):
            fold = json.loads((d / "results/mvsa" / f"fold{k}.json").read_text())
            drops.append(100 * (score(fold["robustness"][cond], head) - score(fold["clean"], head)))
        print(f"    {name:<18} {fmt(drops)}")
print()
for name, r in seeds.items():
    print(f"  {name:<20} fold seconds summed {r['fold_seconds']:.0f}, wall {r['wall_seconds']:.0f}")
