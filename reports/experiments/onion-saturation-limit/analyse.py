"""The saturation limit's choice on the validation episodes, then the report's checks at it.

python3 analyse.py DIR   (DIR holds test_K.json, valid_K_L.json and, once chosen, test_K_L.json)
"""

import json
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[3]
RESULTS = ROOT / "reports/onion_sorting/results"
FOLDS = range(5)
LIMITS = ["0.5", "0.7", "0.9", "1"]
HEADS = ["onion_loc", "eef_loc", "status", "action"]
BASELINES = ["single_view_front", "single_view_side", "single_view_top", "no_gating"]


def accuracies(scores):
    return scores["state"] + [scores["action"]]


def right(scores):
    """Right decisions per head (every head is scored on every sample)."""
    return [round(a * scores["samples"]) for a in accuracies(scores)]


def load(path):
    return json.loads(pathlib.Path(path).read_text())


def reproduced(d):
    """Each retrained fold scores as its committed fold result, clean and every condition."""
    for k in FOLDS:
        got, committed = load(d / f"test_{k}.json"), load(RESULTS / f"mvsa/fold{k}.json")
        same = got["clean"] == committed["clean"] and got["robustness"] == committed["robustness"]
        print(f"fold {k}: {'reproduces' if same else 'DIFFERS FROM'} the committed fold result")
        if not same:
            sys.exit("the study stops: a fold did not reproduce")


def choose(d):
    print("\nValidation episodes (world episodes 5-9), right decisions over the 5 models:")
    print("| limit | clean | " + " | ".join(f"{v}:{c}" for v in ["front", "side", "top"]
                                          for c in ["overexpose", "bad_lighting"]) + " | total |")
    print("| --- " * 9 + "|")
    totals, clean0 = {}, None
    for limit in LIMITS:
        runs = [load(d / f"valid_{k}_{limit}.json") for k in FOLDS]
        clean = sum(sum(right(r["clean"])) for r in runs)
        clean0 = clean if clean0 is None else clean0
        assert clean == clean0, "clean scoring moved with the limit"
        cells, total = [], 0
        for view in ["front", "side", "top"]:
            for spec in ["overexpose", "exposure:0.2,1.5"]:
                key = f"{view}:{spec}"
                n = sum(sum(right(r["robustness"][key])) for r in runs)
                present = sum(r["robustness"][key]["views"][["front", "side", "top"].index(view)]
                              ["present"] for r in runs)
                samples = sum(r["robustness"][key]["samples"] for r in runs)
                cells.append(f"{n} ({present}/{samples} kept)")
                total += n
        totals[limit] = total
        print(f"| {limit} | {clean} | " + " | ".join(cells) + f" | {total} |")
    best = max(totals.values())
    chosen = next(limit for limit in LIMITS if totals[limit] == best)
    print(f"\nchosen: {chosen} ({best} right; 0.5 gives {totals['0.5']})")
    return chosen


def mean(xs):
    return sum(xs) / len(xs)


def validation_drops(d, limit):
    """Descriptive, not a choice: each model's drops on the validation episodes at `limit`."""
    print(f"\nValidation episodes at {limit}: each model's change from clean (onion_loc / eef_loc / status / "
          "action, points), 2980 samples a model")
    runs = [load(d / f"valid_{k}_{limit}.json") for k in FOLDS]
    keys = sorted(runs[0]["robustness"])
    print("| model | clean | " + " | ".join(keys) + " |")
    print("| --- " * (len(keys) + 2) + "|")
    fmt = lambda xs: " / ".join(f"{x:+.2f}" for x in xs)
    means = {key: [] for key in keys}
    for k, r in zip(FOLDS, runs):
        clean = [100 * a for a in accuracies(r["clean"])]
        cells = []
        for key in keys:
            drop = [100 * a - c for c, a in zip(clean, accuracies(r["robustness"][key]))]
            means[key].append(drop)
            cells.append(fmt(drop))
        print(f"| {k} | " + " / ".join(f"{c:.2f}" for c in clean) + " | " + " | ".join(cells) + " |")
    print("| mean | | " + " | ".join(fmt([mean(col) for col in zip(*means[key])]) for key in keys)
          + " |")


def checks(d, limit):
    runs = [load(d / (f"test_{k}.json" if limit == "0.5" else f"test_{k}_{limit}.json"))
            for k in FOLDS]
    clean = [mean([100 * accuracies(r["clean"])[h] for r in runs]) for h in range(4)]
    out = []
    for base in BASELINES:
        b = [load(RESULTS / f"{base}/fold{k}.json") for k in FOLDS]
        for h in range(4):
            value = clean[h] - mean([100 * accuracies(r["clean"])[h] for r in b])
            out.append((f"MVSA-Net - {base}", HEADS[h], value, 0.0, value > 0.0))
    for cond in sorted(runs[0]["robustness"]):
        limit_pts = 5.0 if cond.endswith(":dead") else 3.0
        for h in range(4):
            value = clean[h] - mean([100 * accuracies(r["robustness"][cond])[h] for r in runs])
            out.append((f"drop with {cond}", HEADS[h], value, limit_pts, value <= limit_pts))
    passed = sum(c[4] for c in out)
    print(f"\nThe report's checks, test folds scored at {limit}: {passed} of {len(out)} pass")
    print("clean: " + " / ".join(f"{v:.2f}" for v in clean))
    for what, head, value, lim, ok in out:
        if not ok or what.startswith("drop with front:overexpose"):
            print(f"  {'ok  ' if ok else 'OVER'} {what} {head}: {value:.2f} (limit {lim:g})")


def main():
    d = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else ".")
    reproduced(d)
    chosen = choose(d)
    validation_drops(d, "0.5")
    if chosen != "0.5":
        validation_drops(d, chosen)
    checks(d, "0.5")
    if chosen != "0.5":
        if all((d / f"test_{k}_{chosen}.json").exists() for k in FOLDS):
            checks(d, chosen)
        else:
            print(f"\nnext: score the test folds at {chosen} (test_K_{chosen}.json)")


if __name__ == "__main__":
    main()
