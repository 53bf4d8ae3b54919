#!/usr/bin/env python3
"""The fault harness behind docker/harness.sh: brings up docker/docker-compose.yml, waits until
trajectories flow, then injects the faults a factory floor does (a camera host killed, cut off,
frozen; the fusion server and the router restarted) and checks from outside the containers,
with the host's `mvsa get`, that MVSA detects each one, recovers by itself and loses no step it
had already served. Prints one table row per fault; exits 1 on any failure.

Started by docker/harness.sh (which checks the engine and builds the images); run directly only
with images already built: python3 docker/harness.py --compose 'docker-compose'
"""

import argparse
import json
import os
import re
import shlex
import socket
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COMPOSE_FILE = os.path.join(ROOT, "docker", "docker-compose.yml")
MVSA = os.path.join(ROOT, "target", "debug", "mvsa")
CAMERAS = {"front": "cam-front", "side": "cam-side", "top": "cam-top"}
SERVICES = ["router", *CAMERAS.values(), "fusion"]
REPLY = re.compile(r">> Received \('([^']*)': '(.*?)'\)\n(?=>> Received|\Z)", re.S)


def log(msg):
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


class Failure(Exception):
    pass


class Stack:
    def __init__(self, args):
        self.compose = shlex.split(args.compose) + ["-f", args.compose_file, "-p", args.project]
        self.port = args.port or free_port()
        self.env = dict(os.environ, MVSA_ROUTER_PORT=str(self.port))
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.ids = {}

    def run(self, *cmd, check=True, timeout=120):
        res = subprocess.run(
            cmd, env=self.env, capture_output=True, text=True, timeout=timeout
        )
        if check and res.returncode != 0:
            raise Failure(f"{' '.join(cmd)} failed: {res.stderr.strip() or res.stdout.strip()}")
        return res

    def dc(self, *args, check=True, timeout=180):
        return self.run(*self.compose, *args, check=check, timeout=timeout)

    def container(self, service):
        if service not in self.ids:
            cid = self.dc("ps", "-q", service).stdout.strip()
            if not cid:
                raise Failure(f"no container for service {service}")
            self.ids[service] = cid
        return self.ids[service]

    def network(self, service):
        """The compose network a service's container is on."""
        res = self.docker("inspect", "-f",
                          "{{range $k, $v := .NetworkSettings.Networks}}{{$k}} {{end}}",
                          self.container(service))
        names = res.stdout.split()
        if len(names) != 1:
            raise Failure(f"{service} is on networks {names}, expected one")
        return names[0]

    def docker(self, *args, check=True):
        return self.run("docker", *args, check=check)

    def health(self, service):
        res = self.docker(
            "inspect", "-f", "{{if .State.Health}}{{.State.Health.Status}}{{end}}",
            self.container(service), check=False,
        )
        return res.stdout.strip()

    # Queries from outside the containers, through the router's published port.
    def get(self, selector, timeout_ms=4000):
        try:
            res = subprocess.run(
                [MVSA, "get", "-m", "client", "-e", self.endpoint,
                 "--no-multicast-scouting", "-o", str(timeout_ms), "-s", selector],
                capture_output=True, text=True, timeout=timeout_ms / 1000 + 10,
            )
        except subprocess.TimeoutExpired:
            return None
        if res.returncode != 0:
            return None
        return [payload for _, payload in REPLY.findall(res.stdout)]

    def status(self):
        replies = self.get("mvsa/status")
        if not replies:
            return None
        try:
            return json.loads(replies[0])
        except json.JSONDecodeError as e:
            raise Failure(f"mvsa/status is not JSON ({e}): {replies[0][:200]}")

    def steps(self, since_ns=0, limit=5000):
        """Every step since `since_ns`, following `truncated` pages; None if unreachable."""
        out = {}
        since = since_ns
        for _ in range(1000):
            replies = self.get(f"mvsa/trajectory?since={since};limit={limit};format=json", 15000)
            if not replies:
                return None
            try:
                page = json.loads(replies[0])
            except json.JSONDecodeError as e:
                raise Failure(f"mvsa/trajectory is not JSON ({e}): {replies[0][:200]}")
            new = 0
            for step in page.get("steps", []):
                key = (step["expert"], step["seq"])
                if key not in out:
                    out[key] = step
                    new += 1
            if not page.get("truncated") or not page.get("steps"):
                break
            last = page["steps"][-1]["time_ns"]
            # `since` may be inclusive: step past a page of steps all at one time.
            since = last if new else last + 1
        return out


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def camera_state(status, camera):
    for cam in (status or {}).get("cameras", []):
        if cam.get("camera") == camera:
            return cam
    return None


def view_of(status, camera):
    cam = camera_state(status, camera)
    return (cam or {}).get("view", camera)


def view_present(step, view):
    for v in step.get("views", []):
        if v.get("view") == view:
            return bool(v.get("present"))
    return False


def wait_for(what, limit_s, check, every_s=0.25):
    """Polls `check` until it returns a truthy value; returns (value, seconds waited)."""
    start = time.monotonic()
    while True:
        value = check()
        if value:
            return value, time.monotonic() - start
        if time.monotonic() - start > limit_s:
            raise Failure(f"timed out after {limit_s:.0f} s waiting for {what}")
        time.sleep(every_s)


def max_gap_ms(steps, t0_ns, t1_ns):
    times = sorted(s["time_ns"] for s in steps if t0_ns <= s["time_ns"] <= t1_ns)
    if len(times) < 2:
        return None
    return max(b - a for a, b in zip(times, times[1:])) / 1e6


class Harness:
    def __init__(self, stack, args):
        self.s = stack
        self.args = args
        self.rows = []
        self.max_wait_ms = None
        self.views = {}

    def all_alive(self, status):
        return status is not None and all(
            (camera_state(status, c) or {}).get("alive") for c in CAMERAS
        )

    def flowing_since(self, t_ns, need_views=None):
        """A step after t_ns (with these views present, when given), from a fresh query."""
        steps = self.s.steps(t_ns)
        if not steps:
            return None
        for step in steps.values():
            if step["time_ns"] >= t_ns and all(view_present(step, v) for v in (need_views or [])):
                return step
        return None

    def up(self):
        log(f"compose up (project {self.args.project}, router on {self.s.endpoint})")
        self.s.dc("down", "-v", "--remove-orphans", check=False)
        self.s.dc("up", "-d")
        _, t = wait_for(
            "every service healthy", 120,
            lambda: all(self.s.health(svc) == "healthy" for svc in SERVICES), every_s=1,
        )
        log(f"all services healthy after {t:.1f} s")
        status, _ = wait_for("mvsa/status with every camera alive", 60,
                             lambda: (lambda st: st if self.all_alive(st) else None)(self.s.status()))
        self.views = {c: view_of(status, c) for c in CAMERAS}
        views = list(self.views.values())
        t0 = time.time_ns()
        _, t = wait_for("steps with every view present", 60,
                        lambda: self.flowing_since(t0, views))
        sync = status.get("sync") or {}
        for key, scale in (("max_wait_ms", 1), ("max_wait_ns", 1e-6)):
            if key in sync:
                self.max_wait_ms = float(sync[key]) * scale
        log(f"trajectories flow ({t:.1f} s); status: domain={status.get('domain')} "
            f"steps={status.get('steps')} max_wait_ms={self.max_wait_ms}")
        for cam in status.get("cameras", []):
            log(f"  camera {cam}")
        steps = self.s.steps(0)
        last = max(steps.values(), key=lambda st: st["seq"])
        log(f"mvsa/trajectory: {len(steps)} steps; last: {json.dumps(last)[:400]}")

    def camera_fault(self, name, camera, inject, restore, hold_s, detect_limit_s, recover_limit_s):
        s = self.s
        view = self.views[camera]
        before = s.steps(0)
        if before is None:
            raise Failure("mvsa/trajectory unreachable before the fault")
        log(f"{name}: {len(before)} steps served before")
        t_fault_ns = time.time_ns()
        inject()
        _, detect_s = wait_for(
            f"status to show {camera} down", detect_limit_s,
            lambda: (camera_state(s.status(), camera) or {}).get("alive") is False,
        )
        log(f"{name}: status shows {camera} down after {detect_s:.1f} s")
        # Steps go on without the view.
        _, _ = wait_for(f"steps without view {view}", 10, lambda: (lambda st: st and any(
            not view_present(x, view) and x["time_ns"] >= t_fault_ns for x in st.values()))(
                s.steps(t_fault_ns)))
        time.sleep(hold_s)
        # From a second before the fault, so the gap the fault opened is measured too.
        during = s.steps(t_fault_ns - 10**9) or {}
        absent = [x for x in during.values()
                  if not view_present(x, view) and x["time_ns"] >= t_fault_ns]
        t_restore_ns = time.time_ns()
        gap = max_gap_ms(during.values(), t_fault_ns - 10**9, t_restore_ns)
        restore()
        _, recover_s = wait_for(
            f"{camera} alive again with its view in new steps", recover_limit_s,
            lambda: (camera_state(s.status(), camera) or {}).get("alive")
            and self.flowing_since(t_restore_ns, [view]),
        )
        log(f"{name}: {camera} back in the steps after {recover_s:.1f} s")
        self.finish(name, before, detect_s, recover_s,
                    f"{len(absent)} steps without {view}, max gap {fmt_ms(gap)}",
                    gap_limit_ms=self.gap_limit_ms(),
                    gap=gap, absent=len(absent))

    def gap_limit_ms(self):
        # A step waits at most max_wait for a missing camera; allow a frame period and slack
        # (queries, container scheduling on a loaded 2-core machine).
        return (self.max_wait_ms or 1000) + 1500

    def service_restart(self, name, service, recreate=False):
        s = self.s
        before = s.steps(0)
        if before is None:
            raise Failure("mvsa/trajectory unreachable before the fault")
        last_seq = max(k[1] for k in before) if before else -1
        log(f"{name}: {len(before)} steps served before (last seq {last_seq})")
        t_fault = time.monotonic()
        # A new container (only the named volume carries the store over), or the same one
        # restarted. Both return once it runs again, so poll in parallel.
        if recreate:
            # `rm -v` drops the container's anonymous volumes: only the named one remains.
            compose = " ".join(shlex.quote(a) for a in s.compose)
            cmd = ["sh", "-c", f"{compose} rm -s -f -v {service} && {compose} up -d --no-deps {service}"]
            s.ids.pop(service, None)
        else:
            cmd = ["docker", "restart", "-t", "10", s.container(service)]
        proc = subprocess.Popen(cmd, env=s.env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True)
        _, detect_s = wait_for(f"{service} to stop answering", 30,
                               lambda: s.status() is None, every_s=0.1)
        if proc.wait(timeout=120) != 0:
            raise Failure(f"{' '.join(cmd)}: {proc.stderr.read().strip()}")
        t_restore_ns = time.time_ns()
        views = list(self.views.values())
        _, _ = wait_for(f"{name}: status back with every camera alive", 60,
                        lambda: self.all_alive(s.status()))
        step, _ = wait_for(f"{name}: new steps with every view", 60,
                           lambda: self.flowing_since(t_restore_ns, views))
        recover_s = time.monotonic() - t_fault
        log(f"{name}: steps resume after {recover_s:.1f} s (first new seq {step['seq']})")
        after = s.steps(0) or {}
        new = [k for k in after if k not in before]
        if any(k[1] <= last_seq for k in new):
            raise Failure(f"{name}: new steps reuse seq numbers at or below {last_seq}")
        self.finish(name, before, detect_s, recover_s,
                    f"seq {last_seq} -> {step['seq']}", after=after)

    def finish(self, name, before, detect_s, recover_s, note, after=None, gap=None,
               gap_limit_ms=None, absent=None):
        after = after if after is not None else self.s.steps(0)
        if after is None:
            raise Failure(f"{name}: mvsa/trajectory unreachable after recovery")
        # A step is lost when it is gone, or when its number now names another step.
        lost = [k for k in before
                if k not in after or after[k]["time_ns"] != before[k]["time_ns"]]
        ok = not lost
        why = []
        if lost:
            why.append(f"{len(lost)} steps served before the fault are gone, e.g. {lost[:3]}")
        if absent is not None and absent == 0:
            ok = False
            why.append("no step was served without the faulty view")
        if gap is not None and gap_limit_ms is not None and gap > gap_limit_ms:
            ok = False
            why.append(f"steps stalled {gap:.0f} ms (limit {gap_limit_ms:.0f} ms)")
        self.rows.append((name, detect_s, recover_s, len(lost), note, "ok" if ok else "FAIL"))
        for w in why:
            log(f"{name}: FAIL: {w}")
        # The next fault starts from a healthy stack.
        wait_for("every service healthy again", 60,
                 lambda: all(self.s.health(svc) == "healthy" for svc in SERVICES), every_s=1)

    def run_faults(self):
        s = self.s
        lease = self.args.lease_s
        docker = s.docker

        cam = "front"
        c = s.container(CAMERAS[cam])
        self.camera_fault("kill camera", cam,
                          lambda: docker("kill", c), lambda: docker("start", c),
                          hold_s=3, detect_limit_s=5, recover_limit_s=15)
        cam = "side"
        c = s.container(CAMERAS[cam])
        net = s.network(CAMERAS[cam])
        self.camera_fault("cut camera network", cam,
                          lambda: docker("network", "disconnect", net, c),
                          lambda: docker("network", "connect", "--alias", CAMERAS[cam], net, c),
                          hold_s=3, detect_limit_s=lease + 10, recover_limit_s=lease + 10)
        self.service_restart("recreate fusion server", "fusion", recreate=True)
        self.service_restart("restart router", "router")
        cam = "top"
        c = s.container(CAMERAS[cam])
        self.camera_fault("pause camera past lease", cam,
                          lambda: docker("kill", "-s", "STOP", c),
                          lambda: docker("kill", "-s", "CONT", c),
                          hold_s=3, detect_limit_s=lease + 10, recover_limit_s=lease + 10)

    def final_check(self):
        """Every sequence number from the first to the last step is still served."""
        steps = self.s.steps(0)
        if steps is None:
            raise Failure("mvsa/trajectory unreachable at the end")
        for expert in sorted({k[0] for k in steps}):
            seqs = sorted(k[1] for k in steps if k[0] == expert)
            missing = (seqs[-1] - seqs[0] + 1) - len(seqs)
            log(f"trajectory of {expert}: {len(seqs)} steps, seq {seqs[0]}..{seqs[-1]}, "
                f"{missing} missing")
            if missing:
                raise Failure(f"{missing} sequence numbers of {expert} are missing from the store")

    def table(self):
        head = ("fault", "time to detect", "time to recover", "steps lost", "during the fault", "result")
        rows = [head] + [
            (n, f"{d:.1f} s", f"{r:.1f} s", str(lost), note, res)
            for n, d, r, lost, note, res in self.rows
        ]
        widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
        lines = ["| " + " | ".join(c.ljust(w) for c, w in zip(r, widths)) + " |" for r in rows]
        lines.insert(1, "| " + " | ".join("-" * w for w in widths) + " |")
        return "\n".join(lines)


def fmt_ms(v):
    return "n/a" if v is None else f"{v:.0f} ms"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--compose", default="docker-compose", help="the compose command")
    ap.add_argument("--compose-file", default=COMPOSE_FILE, help="the stack to test")
    ap.add_argument("--project", default="mvsa-harness", help="compose project name")
    ap.add_argument("--port", type=int, default=0, help="router port on the host (default: a free one)")
    ap.add_argument("--lease-s", type=float, default=10.0, help="zenoh session lease")
    ap.add_argument("--keep", action="store_true", help="leave the stack running at the end")
    args = ap.parse_args()
    if not os.access(MVSA, os.X_OK):
        sys.exit(f"error: the host's mvsa binary is missing; run bash docker/build.sh: {MVSA}")

    stack = Stack(args)
    h = Harness(stack, args)
    started = time.monotonic()
    failed = None
    try:
        h.up()
        h.run_faults()
        h.final_check()
    except (Failure, subprocess.TimeoutExpired) as e:
        failed = str(e)
        log(f"FAIL: {e}")
        logs = stack.dc("logs", "--no-color", "--tail", "40", check=False)
        print(logs.stdout[-12000:], file=sys.stderr)
    finally:
        if not args.keep:
            stack.dc("down", "-v", "--remove-orphans", check=False)
    print()
    print(f"docker harness, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
          f"{os.cpu_count()} cores, {time.monotonic() - started:.0f} s")
    print(h.table())
    bad = [r for r in h.rows if r[-1] != "ok"]
    if failed or bad or len(h.rows) < 5:
        print(f"docker harness: FAILED{': ' + failed if failed else ''}")
        return 1
    print("docker harness: passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
