"""The report's 76 checks with each head's decision carried over time by a forward filter whose
evidence temperature is chosen on other folds (README here).

python3 analyse.py DATASET SAMPLES_DIR [ACCURACIES_OUT]   # from the samples
python3 analyse.py ACCURACIES                            # from the committed accuracies.json

SAMPLES_DIR holds one directory per variant (mvsa, single_view_front, single_view_side,
single_view_top, no_gating), each with fold0..fold4 `mvsa-trainer score --samples` files
(`samplesK.jsonl` or `.jsonl.gz`; fold K tests episode K).

The filter, per head and episode: the belief over the head's classes is predicted through the
transitions counted in the fold's four training episodes' labels (add-one smoothing; the first
step, and a step after a gap, start from those episodes' class frequencies), then multiplied by
the evidence, the fused probabilities p of the step raised to 1/T, renormalised and divided by
the class frequencies (a scaled likelihood, as hybrid network-HMM recognisers use). The decision
is the belief's argmax. T = None is no filter: the step's own argmax, the report's decision.

T is chosen per fold and head from GRID on the four other folds' held-out samples of the same
variant, never on the fold's own test episode, by one of two criteria fixed before the results
were seen: `mean` (the primary), the mean accuracy over every condition scored (MVSA-Net: clean
and the study's 15 degraded conditions; the baselines: clean); `clean`, clean accuracy alone.
"""
import gzip, json, os, sys, tomllib
from collections import defaultdict

GRID = [1.0, 0.7, 0.5, 0.35, 0.25, 0.15, 0.1]
VARIANTS = ['mvsa', 'single_view_front', 'single_view_side', 'single_view_top', 'no_gating']
FOLDS = range(5)


def read(path):
    with (gzip.open(path, 'rt') if path.endswith('.gz') else open(path)) as f:
        return [json.loads(line) for line in f]


def samples_file(root, variant, k):
    for name in (f'samples_{k}.jsonl', f'samples_{k}.jsonl.gz', f'fold{k}-samples.jsonl.gz'):
        p = os.path.join(root, variant, name)
        if os.path.exists(p):
            return p
    raise SystemExit(f'no samples of {variant} fold {k} under {root}')


def accuracies(dataset, root):
    """(right, samples): right[variant][fold][condition][head][T], the samples head h decided
    right, T a GRID value or None (no filter); samples[variant][fold], each condition's count."""
    spec = tomllib.load(open(os.path.join(dataset, 'dataset.toml'), 'rb'))['spec']
    classes = {v['name']: v['classes'] for v in spec['state']}
    classes['action'] = spec['action']['classes']
    heads = list(classes)
    truth = {}
    eproot = os.path.join(dataset, 'episodes')
    for ep in sorted(os.listdir(eproot)):
        seq = []
        for line in open(os.path.join(eproot, ep, 'labels.jsonl')):
            e = json.loads(line)['experts'][0]
            seq.append({**e['state'], 'action': e['action']})
        truth[ep] = seq

    def counted(test):
        """Per head: transitions and class frequencies of every episode but `test`."""
        out = {}
        for h in heads:
            index = {c: i for i, c in enumerate(classes[h])}
            t = [[1.0] * len(index) for _ in index]
            freq = [1.0] * len(index)
            for ep, seq in truth.items():
                if ep == test:
                    continue
                for a in seq:
                    freq[index[a[h]]] += 1
                for a, b in zip(seq, seq[1:]):
                    t[index[a[h]]][index[b[h]]] += 1
            out[h] = ([[x / sum(r) for x in r] for r in t], [x / sum(freq) for x in freq])
        return out

    def accuracy(rows, h, T, model):
        """How many of rows (one episode's samples in step order) head h decides right."""
        k = len(classes[h])
        trans, freq = model[h]
        right, belief, last = 0, None, None
        for s in rows:
            p = s['probs'][h] or [1 / k] * k
            if T is None:
                label = max(range(k), key=lambda i: p[i])
            else:
                e = [max(x, 1e-6) ** (1 / T) for x in p]
                z = sum(e)
                e = [x / z / f for x, f in zip(e, freq)]
                if belief is None or s['step'] != last + 1:
                    prior = freq
                else:
                    prior = [sum(belief[i] * trans[i][j] for i in range(k)) for j in range(k)]
                post = [a * b for a, b in zip(prior, e)]
                z = sum(post) or 1.0
                belief = [x / z for x in post]
                label = max(range(k), key=lambda i: belief[i])
            last = s['step']
            right += classes[h][label] == s['truth'][h]
        return right

    acc, samples = {}, {}
    for v in VARIANTS:
        acc[v], samples[v] = {}, {}
        for k in FOLDS:
            rows = defaultdict(list)
            for s in read(samples_file(root, v, k)):
                rows[s['condition']].append(s)
            episodes = {s['episode'] for ss in rows.values() for s in ss}
            assert len(episodes) == 1, (v, k, episodes)
            model = counted(episodes.pop())
            conds = list(rows) if v == 'mvsa' else ['clean']
            samples[v][k] = len(rows['clean'])
            assert all(len(rows[c]) == samples[v][k] for c in conds), (v, k)
            acc[v][k] = {}
            for c in conds:
                ordered = sorted(rows[c], key=lambda s: s['step'])
                acc[v][k][c] = {h: {T: accuracy(ordered, h, T, model) for T in [None] + GRID}
                                for h in heads}
    return acc, samples


def walk(tree, fold, leaf):
    """tree[variant][fold][condition][head] = {T: value}, with each fold key through `fold` and
    each {T: value} map through `leaf(variant, fold, map)`."""
    return {v: {fold(k): {c: {h: leaf(v, fold(k), ts) for h, ts in hs.items()}
                          for c, hs in cs.items()}
                for k, cs in fs.items()}
            for v, fs in tree.items()}


def main():
    if len(sys.argv) == 2:
        # JSON keys are strings: back to folds as ints and T as floats (None for 'none').
        raw = json.load(open(sys.argv[1]))
        right = walk(raw['right'], int, lambda v, k, ts: {
            None if t == 'none' else float(t): a for t, a in ts.items()})
        samples = {v: {int(k): n for k, n in ns.items()} for v, ns in raw['samples'].items()}
    else:
        right, samples = accuracies(sys.argv[1], sys.argv[2])
        if len(sys.argv) > 3:
            with open(sys.argv[3], 'w') as f:
                json.dump({'samples': samples, 'right': walk(right, int, lambda v, k, ts: {
                    'none' if t is None else f'{t:g}': a for t, a in ts.items()})}, f)
    # Percent right; selection sums the counts (integers, so ties are exact and go to the first
    # T of GRID, the largest).
    acc = walk(right, int, lambda v, k, ts: {t: 100 * a / samples[v][k] for t, a in ts.items()})
    heads = list(acc['mvsa'][0]['clean'])
    conditions = sorted(acc['mvsa'][0], key=lambda c: (c != 'clean', c))

    def chosen(v, k, h, criterion):
        others = [j for j in FOLDS if j != k]
        conds = conditions if (v == 'mvsa' and criterion == 'mean') else ['clean']

        def score(T):
            return sum(right[v][j][c][h][T] for j in others for c in conds)
        return max(GRID, key=score)

    def mean(v, c, h, rule):
        return sum(acc[v][k][c][h][rule(v, k, h)] for k in FOLDS) / len(FOLDS)

    rules = {
        'none (the report)': lambda v, k, h: None,
        'filter, T by mean over conditions': lambda v, k, h: chosen(v, k, h, 'mean'),
        'filter, T by clean accuracy': lambda v, k, h: chosen(v, k, h, 'clean'),
    }
    for name, rule in rules.items():
        print(f'\n## {name}\n')
        if 'filter' in name:
            print('T chosen (fold 0..4): ' + '; '.join(
                f'{v} ' + ', '.join(f'{h} ' + '/'.join(f'{rule(v, k, h):g}' for k in FOLDS)
                                     for h in heads)
                for v in VARIANTS) + '\n')
        print('| model | ' + ' | '.join(heads) + ' |')
        print('| --- | ' + ' | '.join('---' for _ in heads) + ' |')
        clean = {v: [mean(v, 'clean', h, rule) for h in heads] for v in VARIANTS}
        for v in VARIANTS:
            print(f'| {v} | ' + ' | '.join(f'{x:.2f}' for x in clean[v]) + ' |')
        beaten = [(v, h) for v in VARIANTS[1:] for i, h in enumerate(heads)
                  if not clean['mvsa'][i] > clean[v][i]]
        print(f'\nMVSA-Net beats every baseline: {16 - len(beaten)} of 16'
              + (f' (not: {", ".join(f"{v} {h}" for v, h in beaten)})' if beaten else ''))
        print('\n| condition | ' + ' | '.join(heads) + ' | over |')
        print('| --- | ' + ' | '.join('---' for _ in heads) + ' | --- |')
        over = 0
        for c in conditions[1:]:
            limit = 5 if c.endswith(':dead') else 3
            drops = [mean('mvsa', c, h, rule) - clean['mvsa'][i] for i, h in enumerate(heads)]
            n = sum(d < -limit for d in drops)
            over += n
            print(f'| {c} | ' + ' | '.join(f'{d:+.2f}' for d in drops) + f' | {n or ""} |')
        print(f'\nRobustness checks within their limits: {4 * (len(conditions) - 1) - over}'
              f' of {4 * (len(conditions) - 1)}; all checks: '
              f'{16 - len(beaten) + 4 * (len(conditions) - 1) - over} of'
              f' {16 + 4 * (len(conditions) - 1)}')


main()
