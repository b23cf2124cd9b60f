"""Two swarm estimators in two network namespaces discover each other over a veth pair and exchange poses.

``python scripts/swarm_netns.py`` (root, or CAP_NET_ADMIN + CAP_SYS_ADMIN): creates the namespaces
``rl_swarm_a<tag>`` / ``rl_swarm_b<tag>`` joined by a veth pair with private addresses 10.213.7.1/24 and
10.213.7.2/24 (nothing else is reachable from them; ``<tag>`` is this run's process id, so concurrent runs on
one machine never touch each other's namespaces), then runs

- in ``a``: the swarm simulator (K = 2) and the estimator of ego 0 (``subscribe_peer_poses``);
- in ``b``: the estimator of ego 1 (``subscribe_peer_poses``), fed across the veth by the simulator in ``a``.

Discovery: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` with ``ROS_STATIC_PEERS`` = the other namespace's
address (unicast discovery of that one peer; no multicast), one ``ROS_DOMAIN_ID``. Success: ego 0 holds its
own estimate of (0, 1) and ego 1's estimate of (1, 0) received from the other namespace, and vice versa;
each side prints ``EXCHANGED ...``. Exit 0 on success, 1 on failure, 3 with ``SKIP: <reason>`` where network
namespaces cannot be created. The namespaces and the veth are removed at the end.
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ADDR = ("10.213.7.1", "10.213.7.2")


def _names(tag: str) -> tuple[tuple[str, str], tuple[str, str]]:
    """This run's namespace and veth names (interface names stay within Linux's 15 characters)."""
    return (f"rl_swarm_a{tag}", f"rl_swarm_b{tag}"), (f"rlva{tag}", f"rlvb{tag}")


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


def _setup(tag: str) -> str | None:
    """Create the namespaces and the veth pair; None, or the reason it is not possible."""
    if os.name != "posix" or subprocess.run(["which", "ip"], capture_output=True).returncode:
        return "the ip tool (iproute2) is not available"
    NS, VETH = _names(tag)
    _teardown(tag)
    r = _ip("netns", "add", NS[0], check=False)
    if r.returncode:
        return f"ip netns add refused ({r.stderr.strip() or 'no permission'}): needs root / CAP_SYS_ADMIN"
    try:
        _ip("netns", "add", NS[1])
        _ip("link", "add", VETH[0], "type", "veth", "peer", "name", VETH[1])
        for ns, dev, addr in zip(NS, VETH, ADDR, strict=True):
            _ip("link", "set", dev, "netns", ns)
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
    except subprocess.CalledProcessError as exc:
        _teardown(tag)
        return f"veth set-up refused: {exc.stderr.strip()}"
    return None


def _teardown(tag: str) -> None:
    NS, VETH = _names(tag)
    for ns in NS:
        _ip("netns", "del", ns, check=False)
    _ip("link", "del", VETH[0], check=False)


def _role(role: str, timeout_s: float, tag: str, done_dir: Path) -> int:
    """Inside a namespace: run this side's nodes until both estimates are held (or the timeout)."""
    sys.path.insert(0, str(ROOT))
    import rclpy
    from rclpy.parameter import Parameter

    from relloc_ros.ros.conversions import shutdown
    from relloc_ros.ros.swarm_estimator import SwarmEstimatorNode, make_executor
    from relloc_ros.ros.swarm_simulator import SwarmSimulatorNode

    ego = 0 if role == "a" else 1
    rclpy.init()
    nodes = []
    try:
        est = SwarmEstimatorNode(parameter_overrides=[
            Parameter("num_uavs", value=2), Parameter("ego_id", value=ego), Parameter("method", value="sdr_toa_aoa"),
            Parameter("window_size", value=15), Parameter("subscribe_peer_poses", value=True),
            Parameter("markers_period_s", value=0.0)])
        nodes.append(est)
        ex = make_executor("events")
        ex.add_node(est)
        if role == "a":
            sim = SwarmSimulatorNode(parameter_overrides=[
                Parameter("num_uavs", value=2), Parameter("seed", value=3), Parameter("samples", value=15),
                Parameter("loop", value=True), Parameter("speedup", value=4.0),
                Parameter("wait_for_subscribers", value=1)])  # (1, 0) is subscribed by ego 1 across the veth
            nodes.append(sim)
            ex.add_node(sim)
        want = {(0, 1), (1, 0)}
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not want <= set(est.book):
            ex.spin_once(timeout_sec=0.1)
        if not want <= set(est.book):
            print(f"FAILED ego {ego}: holds {sorted(est.book)} after {timeout_s} s", flush=True)
            return 1
        peer = (1, 0) if ego == 0 else (0, 1)
        t = est.book[peer].pose.t_m
        print(f"EXCHANGED ego {ego} in {_names(tag)[0][ego]} ({ADDR[ego]}): own {sorted(set(est.pairs))}, "
              f"peer estimate {peer} received, t_m [{t[0]:.2f}, {t[1]:.2f}, {t[2]:.2f}]", flush=True)
        (done_dir / str(ego)).touch()
        while time.monotonic() < deadline and not (done_dir / str(1 - ego)).exists():
            ex.spin_once(timeout_sec=0.1)  # keep serving the other side until it holds both estimates too
        return 0
    finally:
        shutdown(nodes)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--role", choices=("a", "b"), help=argparse.SUPPRESS)
    ap.add_argument("--tag", default=str(os.getpid()), help=argparse.SUPPRESS)
    ap.add_argument("--done-dir", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--timeout", type=float, default=60.0)
    args = ap.parse_args(argv)
    if args.role:
        code = _role(args.role, args.timeout, args.tag, args.done_dir)
        sys.stdout.flush()
        os._exit(code)  # the nodes are destroyed and rclpy is shut down: skip interpreter teardown (DDS threads)
    why = _setup(args.tag)
    NS = _names(args.tag)[0]
    if why:
        print(f"SKIP: {why}")
        return 3
    procs = []
    done_dir = Path(tempfile.mkdtemp(prefix="relloc_netns_"))
    try:
        domain = str(random.SystemRandom().randint(1, 100))
        for k, role in enumerate(("b", "a")):
            me = 1 if role == "b" else 0
            env = dict(os.environ, ROS_DOMAIN_ID=domain, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
                       ROS_STATIC_PEERS=ADDR[1 - me])
            env.setdefault("AMENT_PREFIX_PATH", sys.prefix)
            procs.append(subprocess.Popen(
                ["ip", "netns", "exec", NS[me], sys.executable, __file__, "--role", role, "--tag", args.tag,
                 "--done-dir", str(done_dir), "--timeout", str(args.timeout)],
                env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
            if k == 0:
                time.sleep(0.5)
        ok = True
        for p in procs:
            out, _ = p.communicate(timeout=args.timeout + 60)
            lines = [ln for ln in out.splitlines() if ln.startswith(("EXCHANGED", "FAILED"))]
            print("\n".join(lines) or out[-2000:])
            ok &= p.returncode == 0
        return 0 if ok else 1
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        _teardown(args.tag)
        shutil.rmtree(done_dir, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
