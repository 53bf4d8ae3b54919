"""The README's table from the fold*-<rule>.json beside this script (`python3 md.py`)."""
import json, os, glob

here = os.path.dirname(os.path.abspath(__file__))
rules = ['softmax', 'probability', 'temperature2', 'temperature4', 'uniform']


def fig(x):
    return [v * 100 for v in x['state']] + [x['action'] * 100]


def mean(rows):
    return [sum(r[i] for r in rows) / len(rows) for i in range(4)]


print('| rule | folds | clean | front dead | front overexposed | robustness checks over the limits (of 60) |')
print('| --- | --- | --- | --- | --- | --- |')
for r in rules:
    clean, drops = [], {}
    for f in sorted(glob.glob(os.path.join(here, 'fold[0-9]-%s.json' % r))):
        d = json.load(open(f))
        c = fig(d['clean'])
        clean.append(c)
        for k, x in d['robustness'].items():
            drops.setdefault(k, []).append([a - b for a, b in zip(fig(x), c)])
    over = sum(1 for k, rows in drops.items() for v in mean(rows)
               if v < -(5 if k.endswith('dead') else 3))
    j = lambda v, signed: ' / '.join(('%+.2f' if signed else '%.2f') % x for x in v)
    print('| %s | %d | %s | %s | %s | %d |' % (r, len(clean), j(mean(clean), False),
          j(mean(drops['front:dead']), True), j(mean(drops['front:overexpose']), True), over))
