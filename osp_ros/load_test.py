"""`osp load`: six camera streams into a real node process for a while; what it held.

    osp load [--seconds 60] [--rate 12] [--scale 1.0] [--params FILE] [--out docs/load_test.md]

Three processes on one machine, as beside a vehicle stack: a publisher of six
CompressedImage streams (1600x900 JPEGs of the synthetic world at --scale 1, each camera
published at its nuScenes firing offset and stamped with the wall clock) with their
CameraInfo at --rate; the
`occupancy_node` with the params file (default: the installed config/osp.params.yaml and
the shipped model); and this process, which subscribes to the clouds and /diagnostics and
samples the node's RSS and CPU time from /proc.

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
import threading
import time
from pathlib import Path
from typing import Any

__all__ = ["add_arguments", "cpu_seconds", "measure", "report", "run"]

NODE = "/occupancy_node"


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


# -- the publisher process -------------------------------------------------------------------------


def _write_frames(folder: Path, scale: float, seed: int) -> None:
    """Six JPEGs and their intrinsics of one synthetic frame, for the publisher."""
    from osp_model.data.scene import make_scene
    from osp_model.data.world import render_frame
    from osp_model.rig import CAMERA_NAMES

    from .conversions import rgb_to_compressed_msg

    frame = render_frame(make_scene(seed, num_frames=1), 0, scale=scale, with_gt=False)
    meta = {"size": list(frame.images[0].shape[:2]), "cameras": {}}
    for i, cam in enumerate(CAMERA_NAMES):
        (folder / f"{cam}.jpg").write_bytes(bytes(rgb_to_compressed_msg(frame.images[i], quality=90).data))
        meta["cameras"][cam] = [float(v) for v in frame.intrinsics[i].reshape(-1)]
    (folder / "frames.json").write_text(json.dumps(meta))


def publish(folder: Path, rate: float, control: Path) -> int:
    """Publisher process body: the six streams at `rate` while `control` exists, until SIGINT."""
    import numpy as np
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, CompressedImage

    from osp_model.data.world import camera_time_offsets

    from .conversions import intrinsics_to_camera_info, ns_to_stamp
    from .topics import nuscenes_image_topic, nuscenes_info_topic

    meta = json.loads((folder / "frames.json").read_text())
    size = tuple(meta["size"])
    offsets = camera_time_offsets()  # microseconds
    rclpy.init()
    node = rclpy.create_node("osp_load_camera_rig")
    streams = []
    for cam, k in meta["cameras"].items():
        img = CompressedImage(format="jpeg", data=(folder / f"{cam}.jpg").read_bytes())
        img.header.frame_id = cam
        info = intrinsics_to_camera_info(np.asarray(k).reshape(3, 3), size, frame_id=cam)
        streams.append(
            (
                cam,
                img,
                info,
                node.create_publisher(CompressedImage, nuscenes_image_topic(cam), qos_profile_sensor_data),
                node.create_publisher(CameraInfo, nuscenes_info_topic(cam), qos_profile_sensor_data),
            )
        )
    sent = [0]
    counter = control.with_name("sent")

    # Each camera fires at its own offset in the frame (as the nuScenes rig does, 0-42 ms),
    # stamped with the time it is published. Twelve large messages sent back to back from
    # one process lost the first streams of each burst at the receiver (Fast DDS, SHM and
    # UDP alike), which a real rig of separate drivers firing in turn does not do.
    streams.sort(key=lambda s: offsets[s[0]])

    def tick() -> None:
        if not control.exists():
            return  # wait for the go
        t0 = time.monotonic_ns()
        for cam, img, info, pub_img, pub_info in streams:
            wait = (t0 + 1000 * offsets[cam] - time.monotonic_ns()) / 1e9
            if wait > 0:
                time.sleep(wait)
            img.header.stamp = info.header.stamp = ns_to_stamp(time.time_ns())
            pub_info.publish(info)
            pub_img.publish(img)
        sent[0] += 1
        counter.write_text(str(sent[0]))  # read by the measuring side at the window's ends

    node.create_timer(1.0 / rate, tick)
    print("READY", flush=True)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


# -- the measuring side ----------------------------------------------------------------------------------


class _Watcher:
    """Clouds (with their latency) and the node's diagnostics, on a spinning thread."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import PointCloud2

        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node("osp_load_watcher", context=self.ctx)
        self.lock = threading.Lock()
        self.clouds: list[tuple[float, float, int]] = []  # (receive monotonic, latency s, points)
        self.diag: dict[str, str] = {}
        self.diag_time = 0.0
        self.reports: list[tuple[float, str]] = []  # (time, the node's inference_ms of its last frame)
        self.camera_rates: list[tuple[float, str, str]] = []  # (time, camera, rate_hz the node sees)
        self.node.create_subscription(PointCloud2, f"{NODE}/occupancy", self._on_cloud, 5)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while self.ctx.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:
                if self.ctx.ok():
                    raise

    def _on_cloud(self, msg: Any) -> None:
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        with self.lock:
            self.clouds.append((time.monotonic(), (time.time_ns() - stamp) / 1e9, msg.width * msg.height))

    def _on_diag(self, msg: Any) -> None:
        now = time.monotonic()
        for st in msg.status:
            values = {kv.key: kv.value for kv in st.values}
            with self.lock:
                if st.name.endswith(": occupancy"):
                    self.diag = dict(values, message=st.message)
                    self.diag_time = now
                    self.reports.append((now, values.get("inference_ms", "n/a")))
                elif ": camera " in st.name:
                    self.camera_rates.append((now, st.name.rsplit(" ", 1)[-1], values.get("rate_hz", "0")))

    def fresh_diag(self, after: float, timeout: float = 10.0) -> dict[str, str]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if self.diag_time > after:
                    return dict(self.diag)
            time.sleep(0.05)
        raise RuntimeError("no /diagnostics from the node")

    def close(self) -> None:
        import rclpy

        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)
        self.thread.join(timeout=5.0)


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


def measure(args: argparse.Namespace, log=print) -> dict[str, Any]:
    """Run the three processes; returns the figures (see the module docstring)."""
    from osp_model.rig import CAMERA_NAMES

    from .params import default_params_file
    from .topics import preset_remaps, remap_args

    repo = Path(__file__).resolve().parents[1]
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
        _write_frames(tmp, args.scale, args.seed)
        control = tmp / "go"
        node_log = open(tmp / "node.log", "wb")
        pub_log = open(tmp / "publisher.log", "wb")
        try:
            # The publisher uses the nuScenes bag names; the node's inputs are remapped to them.
            remaps = remap_args(preset_remaps("nuscenes", list(CAMERA_NAMES)))
            node_cmd = [sys.executable, "-m", "osp_ros.occupancy_node", "--ros-args", "--params-file", str(params)]
            node_cmd += remaps
            if args.checkpoint:
                node_cmd += ["-p", f"model.checkpoint:={args.checkpoint}"]
            node = subprocess.Popen(node_cmd, env=env, cwd=repo, stdout=node_log, stderr=subprocess.STDOUT)
            procs.append(node)
            pub = subprocess.Popen(
                [sys.executable, "-m", "osp_ros.load_test", str(tmp), str(args.rate), str(control)],
                env=env,
                cwd=repo,
                stdout=pub_log,
                stderr=subprocess.STDOUT,
            )
            procs.append(pub)
            watcher = _Watcher(domain)
            control.touch()
            log(f"osp load: publishing at {args.rate:g} Hz; waiting for the node's first cloud")
            deadline = time.monotonic() + 300
            while not watcher.clouds:
                if node.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(
                        "the node gave no cloud:\n" + (tmp / "node.log").read_text(errors="replace")[-3000:]
                    )
                time.sleep(0.05)
            rss_first = _rss_bytes(node.pid)
            log(f"osp load: first cloud; {args.warmup:g} s of warm-up")
            time.sleep(args.warmup)  # the allocator's arenas fill over the first tens of sets
            if node.poll() is not None:
                raise RuntimeError("the node died:\n" + (tmp / "node.log").read_text(errors="replace")[-3000:])
            t_start = time.monotonic()
            sent_start = _read_int(tmp / "sent")
            d_start = watcher.fresh_diag(t_start)
            rss_start, cpu_start, pub_cpu_start = _rss_bytes(node.pid), cpu_seconds(node.pid), cpu_seconds(pub.pid)
            own_cpu_start = time.process_time()
            n_start = len(watcher.clouds)
            rss_samples = [(0.0, rss_start)]
            log(f"osp load: measuring {args.seconds:g} s")
            while (now := time.monotonic()) - t_start < args.seconds:
                time.sleep(min(1.0, max(0.0, args.seconds - (now - t_start))))
                rss_samples.append((time.monotonic() - t_start, _rss_bytes(node.pid)))
                if node.poll() is not None:
                    raise RuntimeError("the node died:\n" + (tmp / "node.log").read_text(errors="replace")[-3000:])
            t_end = time.monotonic()
            rss_end, cpu_end, pub_cpu_end = _rss_bytes(node.pid), cpu_seconds(node.pid), cpu_seconds(pub.pid)
            own_cpu = time.process_time() - own_cpu_start
            sent_end = _read_int(tmp / "sent")
            d_end = watcher.fresh_diag(t_end)
            with watcher.lock:
                window = [c for c in watcher.clouds[n_start:] if c[0] <= t_end]
                inference = [float(v) for t, v in watcher.reports if t_start <= t <= t_end and v != "n/a"]
                rates: dict[str, list[float]] = {}
                for t, cam, v in watcher.camera_rates:
                    if t_start <= t <= t_end:
                        rates.setdefault(cam, []).append(float(v))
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
    lat = sorted(c[1] for c in window)
    dropped = {
        k[len("dropped[") : -1]: _counter(d_end, k) - _counter(d_start, k) for k in d_end if k.startswith("dropped[")
    }
    dur = t_end - t_start
    res = {
        "seconds": dur,
        "rate_hz": args.rate,
        "image_size": [int(900 * args.scale), int(1600 * args.scale)],
        "transport": args.transport,
        "params": str(params),
        "sets_published_by_rig": sent_end - sent_start,
        "warmup_s": args.warmup,
        "rss_first_cloud_mib": rss_first / 2**20,
        "rss_start_mib": rss_start / 2**20,
        "rss_end_mib": rss_end / 2**20,
        "rss_growth": rss_end / rss_start - 1,
        "rss_max_mib": max(r for _, r in rss_samples) / 2**20,
        "rss_mib_by_second": [[round(t, 1), round(r / 2**20, 1)] for t, r in rss_samples],
        "node_cpu_cores": (cpu_end - cpu_start) / dur,
        "publisher_cpu_cores": (pub_cpu_end - pub_cpu_start) / dur,
        "watcher_cpu_cores": own_cpu / dur,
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
        "inference_ms_median": statistics.median(inference) if inference else None,
        "camera_rate_hz": {cam: statistics.median(v) for cam, v in sorted(rates.items())},
        "node_exit": node_rc,
        "publisher_exit": pub_rc,
        "node_tracebacks": node_text.count("Traceback"),
        "node_log_tail": node_text[-3000:] if node_rc != 0 or "Traceback" in node_text else "",
    }
    return res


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
        f"| RSS growth over the window | {100 * res['rss_growth']:+.1f}% (target < 5%: "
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


if __name__ == "__main__":  # the publisher process of `osp load`
    sys.exit(publish(Path(sys.argv[1]), float(sys.argv[2]), Path(sys.argv[3])))
