"""This directory's report beside the committed onion report (model 1) and model 17's.

python3 compare.py   (from anywhere; reads ./report.json, ../../onion_sorting/report.json and
../onion-cpu-kind/report.json, and the MVSA-Net fold results of all three)
"""

import json
import pathlib

HERE = pathlib.Path(__file__).resolve().parent
REPORTS = HERE.parents[1]
KINDS = {
    "family 26 model 2 (here)": HERE,
    "family 25 model 1 (committed)": REPORTS / "onion_sorting",
    "family 25 model 17": REPORTS / "experiments/onion-cpu-kind",
}
LOADED = {name: json.loads((d / "report.json").read_text()) for name, d in KINDS.items()}
HEADS = ["onion_loc", "eef_loc", "status", "action"]


def fmt(xs):
    return " / ".join(f"{x:.2f}" for x in xs)


print("checks passed of those each report has")
for name, report in LOADED.items():
    acc = report["acceptance"]
    print(f"  {name:<32} {sum(a['pass'] for a in acc)} of {len(acc)}")
print()

print("clean means (onion_loc / eef_loc / status / action)")
rows = {name: {r["name"]: r for r in rep["rows"]} for name, rep in LOADED.items()}
here = next(iter(LOADED))
for r in LOADED[here]["rows"]:
    print(f"  {r['name']}")
    for name in LOADED:
        other = rows[name].get(r["name"])
        print(f"    {name:<32} {fmt(other['mean']) if other else '-'}")
print()

print("checks: here, committed, model 17, mean of the three (value; limit); * marks a failure")
checks = {
    name: {(a["what"], a["head"]): a for a in rep["acceptance"]} for name, rep in LOADED.items()
}


def fails(value, limit, what):
    # A margin over a baseline must be positive; a drop must stay within its limit.
    return value <= limit if what.startswith("MVSA-Net - ") else value > limit


pooled_failing = 0
for a in LOADED[here]["acceptance"]:
    key = (a["what"], a["head"])
    cells = []
    values = []
    for name in LOADED:
        c = checks[name].get(key)
        cells.append("      -" if c is None else f"{c['value']:+7.2f}{' ' if c['pass'] else '*'}")
        if c is not None:
            values.append(c["value"])
    mean = sum(values) / len(values)
    bad = fails(mean, a["limit"], a["what"])
    pooled_failing += bad
    cells.append(f"{mean:+7.2f}{'*' if bad else ' '}")
    print(f"  {a['what']:<48} {a['head']:<10} {'  '.join(cells)}  limit {a['limit']:g}")
n = len(LOADED[here]["acceptance"])
print(f"  mean of the three samples: {n - pooled_failing} of {n} checks pass")
print()

print("front overexposed, action, per fold: drop in points against the fold's clean action")
for name, d in KINDS.items():
    drops = []
    for k in range(5):
        f = d / "results/mvsa" / f"fold{k}.json"
        fold = json.loads(f.read_text())
        drops.append(100 * (fold["robustness"]["front:overexpose"]["action"] - fold["clean"]["action"]))
    print(f"  {name:<32} {fmt(drops)}")
print()
for name, rep in LOADED.items():
    print(f"  {name:<32} fold seconds summed {rep['fold_seconds']:.0f}, wall {rep['wall_seconds']:.0f}")
