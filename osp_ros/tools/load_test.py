"""`osp load`: six camera streams into a real node process for a while; what it held.

    osp load [--seconds 60] [--rate 12] [--scale 1.0] [--params FILE] [--out docs/load_test.md]

Three processes on one machine, as beside a vehicle stack: a publisher of six
CompressedImage streams (1600x900 JPEGs of the synthetic world at --scale 1, each camera
published at its nuScenes firing offset and stamped with the wall clock) with their
CameraInfo at --rate; the
`occupancy_node` with the params file (default: the installed config/osp.params.yaml and
the shipped model); and this process, which subscribes to the clouds and /diagnostics and
samples the node's RSS and CPU time from /proc. The rig is osp_ros/tools/load_rig.py, the
subscriber side osp_ros/tools/load_watcher.py; this module runs them and writes the report.

The window starts --warmup seconds after the node's first cloud (torch's first passes and the
allocator's arenas take tens of sets to settle) and lasts --seconds. The report: RSS at start
and end (and growth), sets the sync emitted, processed, superseded by a newer set while
inference ran (the node keeps only the latest: its queue cannot grow), dropped by reason, and
the end-to-end latency of every cloud (receive time - anchor stamp: transport, sync, waiting,
inference, publish). It is a measurement, not a test: nothing here asserts a time; the figures
go to stdout and --out.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["add_arguments", "cpu_seconds", "measure", "report", "run"]


def _rss_bytes(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (/proc/<pid>/stat)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _read_int(path: Path) -> int:
    try:
        return int(path.read_text() or 0)
    except (OSError, ValueError):
        return 0


def _percentile(sorted_vals: list[float], q: float) -> float:
    return sorted_vals[min(len(sorted_vals) - 1, int(round(q * (len(sorted_vals) - 1))))]


# -- the measuring side ----------------------------------------------------------------------------------


def _stop(proc: subprocess.Popen, timeout: float = 15.0) -> int | None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
    return proc.returncode


def _counter(diag: dict[str, str], key: str) -> int:
    try:
        return int(diag.get(key, "0"))
    except ValueError:
        return 0


@dataclass
class _Window:
    """What the measured window saw: its ends, the node's counters and resources, the clouds."""

    t_start: float
    t_end: float = 0.0
    sent: tuple[int, int] = (0, 0)  # sets the rig had sent at start, at end
    diag: tuple[dict, dict] = ({}, {})  # the node's diagnostics at start, at end
    rss: tuple[int, int] = (0, 0)
    cpu: tuple[float, float] = (0.0, 0.0)  # the node's
    pub_cpu: tuple[float, float] = (0.0, 0.0)  # the rig's
    own_cpu: float = 0.0
    rss_samples: list = field(default_factory=list)  # (s into the window, bytes)
    clouds: list = field(default_factory=list)  # the watcher's (receive time, latency, points)
    inference: list = field(default_factory=list)  # the node's inference_ms reports
    rates: dict = field(default_factory=dict)  # camera -> rate_hz reports


def _node_log(tmp: Path) -> str:
    return (tmp / "node.log").read_text(errors="replace")[-3000:]


def _start(args, params: Path, env: dict, repo: Path, tmp: Path, logs: tuple, procs: list) -> tuple:
    """The node (inputs remapped to the rig's nuScenes names) and the rig processes."""
    from osp_model.rig import CAMERA_NAMES

    from ..topics import preset_remaps, remap_args

    node_log, pub_log = logs
    remaps = remap_args(preset_remaps("nuscenes", list(CAMERA_NAMES)))
    node_cmd = [sys.executable, "-m", "osp_ros.occupancy_node", "--ros-args", "--params-file", str(params)]
    node_cmd += remaps
    if args.checkpoint:
        node_cmd += ["-p", f"model.checkpoint:={args.checkpoint}"]
    node = subprocess.Popen(node_cmd, env=env, cwd=repo, stdout=node_log, stderr=subprocess.STDOUT)
    procs.append(node)
    pub = subprocess.Popen(
        [sys.executable, "-m", "osp_ros.tools.load_rig", str(tmp), str(args.rate), str(tmp / "go")],
        env=env,
        cwd=repo,
        stdout=pub_log,
        stderr=subprocess.STDOUT,
    )
    procs.append(pub)
    return node, pub


def _first_cloud(args, node: subprocess.Popen, watcher: Any, tmp: Path, log) -> int:
    """Wait for the node's first cloud, then the warm-up; the node's RSS at that first cloud."""
    deadline = time.monotonic() + 300
    while not watcher.clouds:
        if node.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError("the node gave no cloud:\n" + _node_log(tmp))
        time.sleep(0.05)
    rss_first = _rss_bytes(node.pid)
    log(f"osp load: first cloud; {args.warmup:g} s of warm-up")
    time.sleep(args.warmup)  # the allocator's arenas fill over the first tens of sets
    if node.poll() is not None:
        raise RuntimeError("the node died:\n" + _node_log(tmp))
    return rss_first


def _window(args, node: subprocess.Popen, pub: subprocess.Popen, watcher: Any, tmp: Path, log) -> _Window:
    """The measured --seconds: counters, RSS (each second) and CPU at both ends, the clouds."""
    w = _Window(time.monotonic())
    sent_start = _read_int(tmp / "sent")
    d_start = watcher.fresh_diag(w.t_start)
    rss_start, cpu_start, pub_cpu_start = _rss_bytes(node.pid), cpu_seconds(node.pid), cpu_seconds(pub.pid)
    own_cpu_start = time.process_time()
    n_start = len(watcher.clouds)
    w.rss_samples = [(0.0, rss_start)]
    log(f"osp load: measuring {args.seconds:g} s")
    while (now := time.monotonic()) - w.t_start < args.seconds:
        time.sleep(min(1.0, max(0.0, args.seconds - (now - w.t_start))))
        w.rss_samples.append((time.monotonic() - w.t_start, _rss_bytes(node.pid)))
        if node.poll() is not None:
            raise RuntimeError("the node died:\n" + _node_log(tmp))
    w.t_end = time.monotonic()
    rss_end, cpu_end, pub_cpu_end = _rss_bytes(node.pid), cpu_seconds(node.pid), cpu_seconds(pub.pid)
    w.own_cpu = time.process_time() - own_cpu_start
    sent_end = _read_int(tmp / "sent")
    d_end = watcher.fresh_diag(w.t_end)
    w.sent, w.diag = (sent_start, sent_end), (d_start, d_end)
    w.rss, w.cpu, w.pub_cpu = (rss_start, rss_end), (cpu_start, cpu_end), (pub_cpu_start, pub_cpu_end)
    with watcher.lock:
        w.clouds = [c for c in watcher.clouds[n_start:] if c[0] <= w.t_end]
        w.inference = [float(v) for t, v in watcher.reports if w.t_start <= t <= w.t_end and v != "n/a"]
        for t, cam, v in watcher.camera_rates:
            if w.t_start <= t <= w.t_end:
                w.rates.setdefault(cam, []).append(float(v))
    return w


def measure(args: argparse.Namespace, log=print) -> dict[str, Any]:
    """Run the three processes; returns the figures (see the module docstring)."""
    from ..params import default_params_file
    from .load_rig import write_frames
    from .load_watcher import Watcher

    repo = Path(__file__).resolve().parents[2]
    domain = random.Random(os.getpid() ^ time.time_ns()).randint(150, 230)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(repo), env.get("PYTHONPATH")) if p)
    if args.transport == "shm":
        env["FASTDDS_DEFAULT_PROFILES_FILE"] = str(default_params_file().with_name("fastdds_shm.xml"))
    params = Path(args.params) if args.params else default_params_file()
    procs: list[subprocess.Popen] = []
    watcher = None
    with tempfile.TemporaryDirectory(prefix="osp-load-") as tmp_s:
        tmp = Path(tmp_s)
        log(f"osp load: rendering six {int(1600 * args.scale)}x{int(900 * args.scale)} images")
        write_frames(tmp, args.scale, args.seed)
        control = tmp / "go"
        node_log = open(tmp / "node.log", "wb")
        pub_log = open(tmp / "publisher.log", "wb")
        try:
            # The publisher uses the nuScenes bag names; the node's inputs are remapped to them.
            node, pub = _start(args, params, env, repo, tmp, (node_log, pub_log), procs)
            watcher = Watcher(domain)
            control.touch()
            log(f"osp load: publishing at {args.rate:g} Hz; waiting for the node's first cloud")
            rss_first = _first_cloud(args, node, watcher, tmp, log)
            w = _window(args, node, pub, watcher, tmp, log)
            control.unlink()
            time.sleep(0.3)
            pub_rc = _stop(pub)
            node_rc = _stop(node, timeout=30.0)  # its shutdown may wait 10 s for the frame in progress
            node_text = (tmp / "node.log").read_text(errors="replace")
        finally:
            if watcher is not None:
                watcher.close()
            for p in reversed(procs):
                _stop(p)
            node_log.close()
            pub_log.close()
    return _figures(args, params, rss_first, w, (node_rc, pub_rc), node_text)


def rss_growth(samples: list[tuple[float, int]]) -> float:
    """Growth of RSS over a window of (seconds, bytes) samples: the median of its last fifth
    over the median of its first fifth, minus one. Single samples are no measure: the RSS
    of a node that frees and maps its per-set buffers swings by tens of MiB from second to
    second, with no trend."""
    if len(samples) < 2:
        return 0.0
    n = max(1, len(samples) // 5)
    return statistics.median(r for _, r in samples[-n:]) / statistics.median(r for _, r in samples[:n]) - 1


def _figures(args, params: Path, rss_first: int, w: _Window, exits: tuple, node_text: str) -> dict[str, Any]:
    """The figures of `measure` from what the window saw and how the processes ended."""
    node_rc, pub_rc = exits
    d_start, d_end = w.diag
    window = w.clouds
    lat = sorted(c[1] for c in window)
    dropped = {
        k[len("dropped[") : -1]: _counter(d_end, k) - _counter(d_start, k) for k in d_end if k.startswith("dropped[")
    }
    dur = w.t_end - w.t_start
    rss_start, rss_end = w.rss
    return {
        "seconds": dur,
        "rate_hz": args.rate,
        "image_size": [int(900 * args.scale), int(1600 * args.scale)],
        "transport": args.transport,
        "params": str(params),
        "sets_published_by_rig": w.sent[1] - w.sent[0],
        "warmup_s": args.warmup,
        "rss_first_cloud_mib": rss_first / 2**20,
        "rss_start_mib": rss_start / 2**20,
        "rss_end_mib": rss_end / 2**20,
        "rss_growth": rss_growth(w.rss_samples + [(dur, rss_end)]),
        "rss_max_mib": max(r for _, r in w.rss_samples) / 2**20,
        "rss_mib_by_second": [[round(t, 1), round(r / 2**20, 1)] for t, r in w.rss_samples],
        "node_cpu_cores": (w.cpu[1] - w.cpu[0]) / dur,
        "publisher_cpu_cores": (w.pub_cpu[1] - w.pub_cpu[0]) / dur,
        "watcher_cpu_cores": w.own_cpu / dur,
        "sets_emitted": _counter(d_end, "sets_emitted") - _counter(d_start, "sets_emitted"),
        "sets_processed": _counter(d_end, "frames_processed") - _counter(d_start, "frames_processed"),
        "sets_superseded": _counter(d_end, "sets_superseded") - _counter(d_start, "sets_superseded"),
        "frames_failed": _counter(d_end, "frames_failed") - _counter(d_start, "frames_failed"),
        "dropped": {k: v for k, v in dropped.items() if v},
        "clouds_received": len(window),
        "latency_ms": {
            q: 1000 * _percentile(lat, p) for q, p in (("p50", 0.5), ("p90", 0.9), ("p99", 0.99), ("max", 1.0))
        }
        if lat
        else {},
        "points_per_cloud": statistics.median(c[2] for c in window) if window else 0,
        "inference_ms_median": statistics.median(w.inference) if w.inference else None,
        "camera_rate_hz": {cam: statistics.median(v) for cam, v in sorted(w.rates.items())},
        "node_exit": node_rc,
        "publisher_exit": pub_rc,
        "node_tracebacks": node_text.count("Traceback"),
        "node_log_tail": node_text[-3000:] if node_rc != 0 or "Traceback" in node_text else "",
    }


def report(res: dict[str, Any], command: str) -> str:
    """The markdown report of `measure`'s figures."""
    import torch

    from osp_model.bench import machine_line

    lat = res["latency_ms"]
    lines = [
        "# osp load test",
        "",
        f"Machine: {machine_line(torch.device('cpu'))}.",
        f"Command: `{command}`",
        "",
        f"Six {res['image_size'][1]}x{res['image_size'][0]} JPEG streams with CameraInfo at "
        f"{res['rate_hz']:g} Hz into one `occupancy_node` "
        f"process ({res['transport']} transport, params {Path(res['params']).name}) for {res['seconds']:.0f} "
        f"s, after {res['warmup_s']:g} s of warm-up from its first cloud.",
        "",
        "| figure | value |",
        "|---|---|",
        f"| node RSS at the first cloud (MiB) | {res['rss_first_cloud_mib']:.0f} |",
        f"| node RSS at start / end / max of the window (MiB) | {res['rss_start_mib']:.0f} / "
        f"{res['rss_end_mib']:.0f} / {res['rss_max_mib']:.0f} |",
        f"| RSS growth over the window (median of its last fifth / of its first) | {100 * res['rss_growth']:+.1f}% "
        "(target < 5%: "
        f"{'met' if res['rss_growth'] < 0.05 else 'MISSED'}) |",
        f"| sets published by the rig | {res['sets_published_by_rig']} |",
        f"| complete sets from the sync | {res['sets_emitted']} |",
        f"| sets processed (clouds published) | {res['sets_processed']} ({res['clouds_received']} received here) |",
        f"| sets superseded while the model ran (latest only) | {res['sets_superseded']} |",
        f"| sets dropped by the sync | {sum(res['dropped'].values())}"
        + (" (" + ", ".join(f"{k}: {v}" for k, v in sorted(res["dropped"].items())) + ")" if res["dropped"] else "")
        + " |",
        f"| frames failed | {res['frames_failed']} |",
        "| end-to-end latency p50 / p90 / p99 / max (ms) | "
        + (" / ".join(f"{lat[q]:.0f}" for q in ("p50", "p90", "p99", "max")) if lat else "n/a")
        + " |",
        f"| points per cloud (median) | {res['points_per_cloud']:.0f} |",
        "| node's inference time per set (median of its reports, ms) | "
        + ("n/a" if res["inference_ms_median"] is None else f"{res['inference_ms_median']:.0f}")
        + " |",
        "| images per second the node took, per camera (median) | "
        + (", ".join(f"{c} {v:.1f}" for c, v in res["camera_rate_hz"].items()) or "n/a")
        + " |",
        f"| CPU cores busy (of {os.cpu_count()}): node / camera publisher / this watcher | "
        f"{res['node_cpu_cores']:.2f} / {res['publisher_cpu_cores']:.2f} / {res['watcher_cpu_cores']:.2f} |",
        f"| node exit status after SIGINT / tracebacks in its log | {res['node_exit']} / {res['node_tracebacks']} |",
        "",
        "- latency = receive time here - the anchor image's stamp (wall clock): DDS transport, sync, "
        "waiting for the worker, inference, publish",
        "- processed + superseded = complete sets (one may be in flight at the end): the node holds one "
        "pending set, so its queue cannot grow",
    ]
    return "\n".join(lines) + "\n"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=60.0, help="measured window after the first cloud")
    p.add_argument("--rate", type=float, default=12.0, help="frame sets per second the rig publishes")
    p.add_argument("--scale", type=float, default=1.0, help="image scale of the 1600x900 rig")
    p.add_argument("--params", help="node params file (default: the installed config/osp.params.yaml)")
    p.add_argument("--checkpoint", help="model checkpoint (default: the params' model.checkpoint)")
    p.add_argument(
        "--transport",
        choices=["shm", "udp"],
        default="shm",
        help="shm: config/fastdds_shm.xml (the README's advice); udp: Fast DDS defaults",
    )
    p.add_argument("--seed", type=int, default=3, help="scene of the synthetic frame")
    p.add_argument(
        "--warmup",
        type=float,
        default=60.0,
        help="seconds after the first cloud before the window starts (RSS settles)",
    )
    p.add_argument("--out", default="docs/load_test.md", help="markdown report ('' to skip)")
    p.add_argument("--json", help="also write the figures as JSON here")


def run(args: argparse.Namespace) -> int:
    if args.seconds <= 0 or args.rate <= 0 or args.scale <= 0 or args.warmup < 0:
        print("osp load: --seconds, --rate and --scale must be > 0, --warmup >= 0", file=sys.stderr)
        return 2
    try:
        res = measure(args, log=lambda m: print(m, file=sys.stderr, flush=True))
    except RuntimeError as exc:
        print(f"osp load: {exc}", file=sys.stderr)
        return 1
    cmd = "osp load" + "".join(
        f" --{k} {v}"
        for k, v in (
            ("seconds", f"{args.seconds:g}"),
            ("warmup", f"{args.warmup:g}"),
            ("rate", f"{args.rate:g}"),
            ("scale", f"{args.scale:g}"),
            ("transport", args.transport),
        )
    )
    if args.params:
        cmd += f" --params {args.params}"
    md = report(res, cmd)
    print(md)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(md)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0
