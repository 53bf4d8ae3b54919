"""An external client: the PyPI eclipse-zenoh package queries the fusion server.

usage: query_trajectory.py ENDPOINT

Connects as a Zenoh client to ENDPOINT, queries `mvsa/trajectory` (JSON and mdp),
`mvsa/status` and a malformed selector, checks what comes back and prints one JSON summary
line. Exits non-zero on anything unexpected.
"""

import json
import sys

import zenoh


def get(session, selector):
    replies = list(session.get(selector, timeout=10.0))
    if len(replies) != 1:
        sys.exit(f"{selector}: {len(replies)} replies, expected exactly one")
    reply = replies[0]
    if reply.ok is not None:
        return True, str(reply.ok.key_expr), str(reply.ok.encoding), reply.ok.payload.to_string()
    return False, None, str(reply.err.encoding), reply.err.payload.to_string()


def main():
    endpoint = sys.argv[1]
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as session:
        ok, key, encoding, body = get(session, "mvsa/trajectory?since=0;limit=20")
        if not ok:
            sys.exit(f"trajectory query failed: {body}")
        page = json.loads(body)
        steps = page["steps"]
        if not steps or len(steps) > 20:
            sys.exit(f"expected 1..20 steps, got {len(steps)}")
        seqs = [s["seq"] for s in steps]
        if seqs != list(range(seqs[0], seqs[0] + len(seqs))):
            sys.exit(f"seqs not contiguous: {seqs}")
        for s in steps:
            names = [p["name"] for p in s["states"]]
            if names != ["onion_loc", "eef_loc", "status"]:
                sys.exit(f"state variables {names}")
            if not 0.0 <= s["action"]["prob"] <= 1.0:
                sys.exit(f"action prob {s['action']['prob']}")

        ok, _, _, body = get(session, "mvsa/trajectory?limit=20;format=mdp")
        mdp = json.loads(body)
        if not ok or mdp["state_count"] != 48 or len(mdp["rows"]) != len(steps):
            sys.exit(f"mdp reply: {body[:300]}")
        for row, s in zip(mdp["rows"], steps):
            o, e, st = (p["index"] for p in s["states"])
            if row[3] != o + 4 * (e + 4 * st):
                sys.exit(f"state id {row[3]} for {o},{e},{st}")

        ok, _, _, body = get(session, "mvsa/status")
        status = json.loads(body)
        if not ok or [c["camera"] for c in status["cameras"]] != ["front", "side", "top"]:
            sys.exit(f"status: {body[:300]}")

        ok, _, _, body = get(session, "mvsa/trajectory?color=blue")
        err = json.loads(body)
        if ok or "valid_parameters" not in err:
            sys.exit(f"malformed query answered: {body[:300]}")

    print(json.dumps({
        "key": key,
        "encoding": encoding,
        "steps": len(steps),
        "first_seq": seqs[0],
        "mdp_rows": len(mdp["rows"]),
        "error_reply": err["error"],
    }))


if __name__ == "__main__":
    main()
