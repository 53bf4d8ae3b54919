"""Linear probes of the patrol heading (README.md): python3 probe.py MODE, with DATA the dataset.

MODE: crop_native (box from the 160x96 frame, 12x8 RGB), crop_input (box from the 100x60 network
input), masked_frame (the whole masked 100x60 input, every second pixel), box_mask_only (which
pixels are in the box: position and size only). Episodes 0-3 train, episode 4 is scored.
"""
import json, os, sys
import numpy as np
from PIL import Image

MODE = sys.argv[1] if len(sys.argv) > 1 else "crop_native"
ROOT = os.environ.get("DATA", ".cache/datasets/patrol") + "/episodes"
H = {"north": 0, "south": 1, "east": 2, "west": 3}
SW, SH, DW, DH = 160, 96, 100, 60
# The nearest-pixel resampling of mvsa_model::manifest::Preprocessing.
XS = np.minimum((2 * np.arange(DW) + 1) * SW // (2 * DW), SW - 1)
YS = np.minimum((2 * np.arange(DH) + 1) * SH // (2 * DH), SH - 1)


def features(img, b):
    if MODE == "crop_native":
        crop = img[b["y0"]:b["y1"] + 1, b["x0"]:b["x1"] + 1]
        return np.asarray(Image.fromarray(crop).resize((12, 8)), np.float32).ravel() / 255
    small = img[YS][:, XS]
    kx = (XS >= b["x0"]) & (XS <= b["x1"])
    ky = (YS >= b["y0"]) & (YS <= b["y1"])
    if kx.sum() < 2 or ky.sum() < 2:
        return None
    if MODE == "crop_input":
        crop = small[ky][:, kx]
        return np.asarray(Image.fromarray(crop).resize((12, 8), Image.NEAREST), np.float32).ravel() / 255
    inside = np.outer(ky, kx)[:, :, None]
    if MODE == "masked_frame":
        return (small.astype(np.float32) / 255 * inside)[::2, ::2].ravel()
    return np.repeat(inside, 3, 2)[::2, ::2].ravel().astype(np.float32)


def logreg(x, y, xt, k=4, it=300, lr=0.5, l2=1e-3):
    mu, sd = x.mean(0), x.std(0) + 1e-3
    x, xt = (x - mu) / sd, (xt - mu) / sd
    w, b, yh = np.zeros((x.shape[1], k), np.float32), np.zeros(k, np.float32), np.eye(k, dtype=np.float32)[y]
    for _ in range(it):
        z = x @ w + b
        p = np.exp(z - z.max(1, keepdims=True))
        p /= p.sum(1, keepdims=True)
        g = p - yh
        w -= lr * (x.T @ g / len(x) + l2 * w)
        b -= lr * g.mean(0)
    return (xt @ w + b).argmax(1), (x @ w + b).argmax(1)


for cam in ["cam1", "cam2"]:
    E, Y, X = [], [], []
    for e in range(5):
        ep = f"{ROOT}/ep{e:06d}"
        for line in open(f"{ep}/labels.jsonl"):
            d = json.loads(line)
            heading = {x["name"]: x["state"]["heading"] for x in d["experts"]}
            c = d["cameras"][cam]
            for b in c.get("boxes", []):
                if b["visible_fraction"] < 0.6:
                    continue
                img = np.asarray(Image.open(f"{ep}/{cam}/rgb/{c['frame']:06d}.png").convert("RGB"))
                f = features(img, b)
                if f is not None:
                    E.append(e), Y.append(H[heading[b["id"]]]), X.append(f)
    E, Y, X = np.array(E), np.array(Y), np.stack(X)
    tr, te = E < 4, E == 4
    pt, ptr = logreg(X[tr], Y[tr], X[te])
    print(f"{MODE} {cam}: heading held out {(pt == Y[te]).mean():.3f} of {te.sum()}, "
          f"train fit {(ptr == Y[tr]).mean():.3f}, majority {np.bincount(Y[te]).max() / te.sum():.3f}")
